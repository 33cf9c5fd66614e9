"""The simulated world: the true field, where the robots truly are, and their sensors.

Robots reach it only through their `WorldBody` (the `swarm.robot.Body` of the simulation).
Sensor noise is drawn from (seed, step, robot), so a measurement does not depend on the order
in which robots measure or on which process hosts them.
"""

from __future__ import annotations

import math

import numpy as np

from swarm.layers.information import CellGrid

from ..field import cell_values, load_field, perlin_field
from ..scenario import PERLIN, START_SPACING_RADII, Scenario, parse_ids

FORMATION_STREAM = 10
SENSOR_STREAM = 11


def true_image(scenario: Scenario) -> np.ndarray:
    world = scenario.world
    if world.field == PERLIN:
        return perlin_field(world.field_index, world.octaves)
    return load_field(world.field)


def start_positions(scenario: Scenario) -> np.ndarray:
    """Corner: a square block in the corner of minimum x and maximum y, the field image's last
    row and first column, where the reference starts; random: uniform, at least 4 r_R apart."""
    n = scenario.robots.count
    size = scenario.world.size_m
    radius = scenario.robots.radius_m
    spacing = START_SPACING_RADII * radius
    if scenario.robots.formation == "corner":
        columns = math.ceil(math.sqrt(n))
        index = np.arange(n)
        offsets = np.column_stack([index % columns, index // columns]) * spacing + spacing / 2.0
        return np.column_stack([offsets[:, 0], size - offsets[:, 1]])
    rng = np.random.default_rng([scenario.scenario.seed, FORMATION_STREAM])
    # Placed robots by square bucket of side `spacing`: a candidate too close to one of them
    # lies in one of the nine buckets around it, so each check is over a few robots, not all.
    buckets: dict[tuple[int, int], list[np.ndarray]] = {}
    positions: list[np.ndarray] = []
    while len(positions) < n:
        candidate = rng.uniform(radius, size - radius, size=2)
        column, row = int(candidate[0] // spacing), int(candidate[1] // spacing)
        near = [p for dc in (-1, 0, 1) for dr in (-1, 0, 1) for p in buckets.get((column + dc, row + dr), ())]
        if all(np.hypot(*(candidate - p)) >= spacing for p in near):
            positions.append(candidate)
            buckets.setdefault((column, row), []).append(candidate)
    return np.array(positions)


class World:
    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.grid = CellGrid(scenario.world.size_m, scenario.world.cell_m)
        self.image = true_image(scenario)
        self.truth = cell_values(self.image, scenario.world.size_m, scenario.world.cell_m).ravel()
        self.centres = self.grid.centres()
        self.positions = start_positions(scenario)
        self.velocities = np.zeros_like(self.positions)
        faults = scenario.faults
        self.bias = np.zeros(len(self.positions))
        self.bias[parse_ids(faults.biased_robots)] = faults.bias
        # What each stuck sensor reads everywhere (NaN: not stuck): psi where its robot starts.
        self.stuck = np.full(len(self.positions), np.nan)
        stuck = parse_ids(faults.stuck_robots)
        self.stuck[stuck] = self.truth[self.grid.cells_of(self.positions[stuck])]

    def body(self, robot_id: int) -> "WorldBody":
        return WorldBody(self, robot_id)

    def sense(self, robot_id: int, step: int) -> tuple[np.ndarray, np.ndarray]:
        """psi plus Gaussian noise at every cell whose centre is within r_S, as measured at `step`;
        a stuck sensor's one value instead, and a biased sensor's offset on top (`[faults]`)."""
        cells = self.grid.cells_within(self.positions[robot_id], self.scenario.world.sensor_radius_m)
        rng = np.random.default_rng([self.scenario.scenario.seed, SENSOR_STREAM, step, robot_id])
        noise = rng.normal(0.0, self.scenario.information.sigma_psi, size=cells.size)
        stuck = self.stuck[robot_id]
        readings = self.truth[cells] + noise if np.isnan(stuck) else np.full(cells.size, stuck)
        return cells, readings + self.bias[robot_id] if self.bias[robot_id] else readings

    def move(self, robot_id: int, state: np.ndarray) -> None:
        """Motion is exact and the world has no walls: a robot is where its plan took it. (Clipping
        here would put robots where their own collision avoidance does not think they are.)"""
        self.positions[robot_id] = state[:2]
        self.velocities[robot_id] = state[2:4]


class WorldBody:
    def __init__(self, world: World, robot_id: int):
        self.world = world
        self.robot_id = robot_id

    def sense(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        return self.world.sense(self.robot_id, step)

    def move_to(self, state: np.ndarray) -> None:
        self.world.move(self.robot_id, state)
