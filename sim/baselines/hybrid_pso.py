"""The Hybrid PSO baseline (Ebert, Berlinger, Haghighat, Nagpal, IROS 2022) in our world.

Robots search for the source (the field's minimum) by particle swarm optimisation over their own
perfect samples and what they hear, flood their knowledge over several hops, and once they have
decided (they know a value below psi*) disperse to spread the news. It runs in the same
world as the GBP swarm: `World(scenario)` gives the true cells, the start positions and the
seed; the speed limit, time step, sensor radius, radio range and communication failures are the
scenario's; metrics are taken by `sim.world.metrics.Metrics` and the result is a `sim.run.results.RunResult`
whose summary has the GBP runner's keys plus ``"method": "hybrid-pso"``.

    from sim.scenario import load_scenario
    from sim.baselines.hybrid_pso import HybridPSOParams, run_hybrid_pso
    result = run_hybrid_pso(load_scenario("scenarios/source_seeking.toml"), HybridPSOParams(omega_mode="add"))
    result.summary["completion_time_s"]

State machine (per robot; the original's INIT is folded into the start, SEND_HOME, GO_HOME and
HOME are not needed). Transitions are checked every step, after sensing and communication, in
this order, so a robot may pass SPREAD -> DO_PSO -> DECIDED within one step:

- start (INIT): draw a uniformly random point of the world (the spread target) and a random
  velocity (uniform heading, speed uniform in [0, V_max]), "replicating PSO's dispersed initial
  state"; state SPREAD.
- SPREAD -> DO_PSO when the robot arrived at its spread target in the previous step, or as soon
  as the best value it knows is strictly below psi* (as released: ``min_val < end_val``). The
  first PSO update is made in the step of the transition.
- DO_PSO -> DECIDED once the best value it knows (own or heard) is below psi*. It keeps its
  velocity until the next dispersion update, which all decided robots make together at the steps
  that are multiples of the dispersion period (a global schedule, as the released code's
  ``tick % boids_step_interval == 2``).
- DECIDED is final; the robot keeps sensing and broadcasting.

PSO (DO_PSO). At each update, per axis d, with fresh uniform r_p, r_g in [0, 1) drawn from
``default_rng([seed, PSO_STREAM, robot, step])`` (`pso_draws`):

    multiply (textbook, the default):  v_d <- omega * v_d    + [c_p r_p (p_d - x_d) + c_g r_g (g_d - x_d)] / tick_s
    add (the authors' released code):  v_d <- (omega + v_d)  + [c_p r_p (p_d - x_d) + c_g r_g (g_d - x_d)] / tick_s

then v is clipped to V_max (direction kept). The robot then moves at v, reflected at the walls
(a reflection flips that component of v, which is kept flipped), until its next update, which
comes max(1, min(t - t_p, t - t_g, T)) steps later (`update_interval_steps`), t_p and t_g being
the steps at which its personal and group best last improved and T the interval bound. Personal
best p: the robot's own sample, replaced only by an own sample that is strictly better than p
and at or below the group best known before that sample. Group best g: the minimum over its
own samples and everything it heard; the best value and its location are never forgotten,
even when the table entry they came from expires.

Communication. Every broadcast period each robot that knows a best broadcasts its id, best value
and location, position, velocity and its whole table of other robots' entries (value, location,
position, velocity, and the step the entry was first heard, "tick_added"). A robot within r_C of
the sender at send time receives it: the sender's own entry is stored stamped with the current
step; an entry of the sender's table replaces the receiver's entry for that robot only when its
stamp is newer; so knowledge floods one hop per broadcast. All robots send before any receives
(a synchronous exchange: the lockstep runner's "sent at step t, used at step t + 1" with no
movement in between). Entries expire ``table_timeout_s`` after their stamp.

Dispersion (DECIDED). Every ``disperse_period_s`` the robot takes the robots it heard directly
during the last period (their positions as broadcast) and sums a Lennard-Jones-style push along
the directions away from them, weight (sigma/d)^6 - (sigma/d)^3 (the released 6-3 exponents;
positive, i.e. repulsive, for d < sigma = ``disperse_distance`` * r_C; d floored at 2 r_R). Its
new heading is its current heading plus ``repulsion_gain`` times that push, or, when it heard
nobody, its current heading plus ``isolated_jitter`` times a random unit vector ("a small random
heading when isolated"; entry `robot` of n angles drawn from ``[seed, DISPERSE_STREAM, step]``,
`disperse_angles`). Decided robots move at V_max along that heading, reflected at the walls.

Choices made where the original, or what is known of it, is silent or does not fit our world
--------------------------------------------------------------------------------------------
- Time and distance conversion. The original world is a 384 x 384 grid crossed at one cell per
  tick, and its Perlin field is the same image ours stretches over D x D metres. One original
  tick is therefore taken as the time our robot needs to cross 1/384 of the world at V_max:
  ``tick_s = D / (384 V_max)`` = 0.0521 s for the source-seeking world (D = 100 m, V_max =
  5 m/s), which the defaults assume; `HybridPSOParams.for_world` rescales them for another world.
  Hence: T = 128 ticks = 6.67 s (a leg of at most a third of the world, as there),
  table timeout = 512 ticks (the middle of the released 256..1024) = 26.7 s, dispersion every
  8 ticks = 0.42 s (4 steps at dT = 0.1 s), broadcast every other tick = 0.104 s, which at
  dT = 0.1 s rounds to every step. Every period is rounded to whole steps, at least one.
- Velocity units. The original's PSO velocity is in cells per tick, and its attraction terms
  are displacements in cells read as cells per tick; here they are displacements in metres
  divided by ``tick_s``, which keeps the original's ratio of the attraction terms to the speed
  limit. As there, the robot moves at the clipped velocity for the whole interval (the
  original walks to x + v T, cut to the interval's length, at one cell per tick). A consequence,
  there as here: a best more than about V_max tick_s / r (0.26 m / r) away already pulls harder
  than the speed limit, so the kept velocity of the "add" mode matters only close to the bests,
  and the two modes give nearly the same runs.
- The interval to the next update is computed at each update from t - t_p and t - t_g at that
  moment and not revised when a better value arrives mid-leg. t_p and t_g change only when the
  personal or group best strictly improves (own or heard).
- Before the robot has a personal (group) best, the c_p (c_g) term is zero. This only happens
  when it heard a group best before its first own sample.
- Sensing is perfect (the true cell value), but at the GBP robots' rate and footprint: every
  ``information.period_s`` (1 s) a robot reads every cell whose centre is within
  ``world.sensor_radius_m`` (10 m). The original samples the 3 x 3 cells around it every tick.
  A sample's location is the cell's centre; ties go to the lowest cell index.
- Communication failure: ``transport.radio.Radio.failing(step)``, the same seeded draw as the GBP
  runner; a failing robot neither sends nor receives during that step, but it senses and keeps
  moving, as the GBP robots do. A broadcast it would have sent counts as withheld.
- Range: ``Radio.reach``'s rule (squared distance <= r_C^2), between the positions at send
  time, computed for all pairs at once.
- Dispersion neighbours are those heard directly (entries whose sender was the robot itself) in
  the last dispersion period; the released code also used fresh relayed entries and an alignment
  term, left out here. Robots never avoid each other (the original has no collision avoidance);
  collisions are counted as for GBP.
- Walls: the world's edges [0, D] (the GBP robots have none: their goals lie inside); spread targets are
  uniform over [0, D)^2. Start positions are the scenario's (`World.start_positions`: corner or
  random), where the original always starts in a corner.
- Known behaviour, kept as it is: with omega = 0 the PSO stagnates at a local minimum once every
  robot's p and g are the same cell (they oscillate through it, or stop on it), so a run whose
  spread phase finds no cell below psi* may never complete (e.g. 5 robots in
  scenarios/source_seeking.toml).
- Metrics. A robot's belief psi of a cell is the true value for every cell it has sensed or
  heard of (the locations of its group best and of every table entry it received), 1.0 otherwise;
  it forgets none of them. zeta (visited) is 1 for the same cells: a cell is visited when the
  robot knows its value. found_fraction, coverage, RMS and collisions (closer than 2 r_R) are
  `Metrics`'. The run stops like the GBP runner: at ``run.duration_s``, or, for source seeking
  with ``run.stop_when_done``, at the first metric sample with found_fraction = 1.
- The target. The original decides at or below its target grey level (1/255), the lowest
  value it counts as found; here a source is a cell strictly below psi* (docs/design.md section 5), so
  a robot decides strictly below psi*, as it starts PSO: deciding on a cell of exactly psi*
  would stop its search on a value that is not the source.
- Message weight: 8 bytes per number; a broadcast is 9 numbers (id, value, location x and y,
  position x and y, velocity x and y, step) plus 9 per table entry. messages_sent counts
  broadcasts, not deliveries; bytes_sent_per_robot_by_layer has the single layer "hybrid_pso";
  non_finite_messages, messages_rejected and records_rejected are 0, robots_lost is empty and
  unreported_step_s None (it
  runs in one process, with no network). The parameters that ran
  are recorded under ``summary["scenario"]["hybrid_pso"]``, where a ``[hybrid_pso]`` section
  would be.
- Every draw comes from a generator seeded by ``[seed, STREAM, robot]`` (start), ``[seed, STREAM,
  robot, step]`` (PSO) or ``[seed, STREAM, step]`` (dispersion: one generator per step for all
  robots, robot i taking entry i, which is cheaper and still independent of which robots are
  due); no global generator. Streams 20 (start), 21 (PSO), 22 (dispersion) are disjoint from the
  world's (10, 11) and the radio's (1). A run depends only on its scenario and parameters.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from swarm.config import param
from transport.radio import Radio, pairs_within

from ..run.summary import peak_rss_kib
from ..run.settings import schedule
from ..world.metrics import BeliefFigures, Metrics, Sample
from ..run.results import RunResult
from ..run.summary import common_summary
from ..scenario import FaultParams, Scenario, ScenarioError
from ..world.world import World

__all__ = [
    "DECIDED",
    "DO_PSO",
    "HybridPSOParams",
    "HybridPSOSwarm",
    "METHOD",
    "SPREAD",
    "clip_speed",
    "disperse_angles",
    "lennard_jones_weight",
    "original_tick_s",
    "pso_draws",
    "pso_velocity",
    "reflect",
    "run_hybrid_pso",
    "update_interval_steps",
]

METHOD = "hybrid-pso"
LAYER = "hybrid_pso"

INIT_STREAM = 20
PSO_STREAM = 21
DISPERSE_STREAM = 22

SPREAD, DO_PSO, DECIDED = 0, 1, 2
STATE_NAMES = ("SPREAD", "DO_PSO", "DECIDED")

REFERENCE_ARENA_CELLS = 384
NUMBERS_PER_ENTRY = 9
BYTES_PER_NUMBER = 8
NEVER = -(1 << 40)  # the stamp of an empty table entry; far below any step, and safe to multiply by n


def original_tick_s(world_size_m: float, max_speed_mps: float) -> float:
    """One tick of the original: the time to cross 1/384 of the world at the speed limit."""
    return world_size_m / (REFERENCE_ARENA_CELLS * max_speed_mps)


TICK_S = original_tick_s(100.0, 5.0)


@dataclass(frozen=True)
class HybridPSOParams:
    """[hybrid_pso]: the Hybrid PSO baseline; defaults are the authors' best, for D = 100 m, V_max = 5 m/s."""

    omega: float = param(0.0, "PSO inertia omega: multiplies, or is added to, the previous velocity (omega_mode)", 0.0)
    c_p: float = param(1.0, "weight c_p of the pull towards the personal best", 0.0)
    c_g: float = param(1.0, "weight c_g of the pull towards the group best", 0.0)
    omega_mode: str = param(
        "multiply",
        'how omega enters: "multiply" v <- omega v + ... (textbook) or "add" v <- (omega + v) + ... (released code)',
        choices=("multiply", "add"),
    )
    tick_s: float = param(
        TICK_S, "seconds of one original tick (D / (384 V_max)); the PSO attraction terms are metres per tick", 0.0,
        exclusive_minimum=True,
    )
    interval_bound_s: float = param(
        128 * TICK_S, "upper bound T of the variable PSO update interval (the original's 128 ticks)", 0.0,
        exclusive_minimum=True,
    )
    broadcast_period_s: float = param(
        2 * TICK_S, "seconds between broadcasts (every other tick in the original); rounded to steps", 0.0,
        exclusive_minimum=True,
    )
    table_timeout_s: float = param(
        512 * TICK_S, "seconds after which a heard table entry expires (256..1024 ticks in the original)", 0.0,
        exclusive_minimum=True,
    )
    disperse_period_s: float = param(
        8 * TICK_S, "seconds between dispersion updates of decided robots (8 ticks in the original)", 0.0,
        exclusive_minimum=True,
    )
    disperse_distance: float = param(
        1.0, "Lennard-Jones target distance of the dispersion, in multiples of r_C", 0.0, exclusive_minimum=True
    )
    repulsion_gain: float = param(
        1.0, "weight of the neighbours' push against the current heading when dispersing", 0.0
    )
    isolated_jitter: float = param(
        0.5, "weight of a random heading against the current one for an isolated decided robot", 0.0
    )

    @classmethod
    def for_world(cls, world_size_m: float, max_speed_mps: float, **changes) -> "HybridPSOParams":
        """The defaults with every tick-based period rescaled to a D x D world at V_max."""
        tick = original_tick_s(world_size_m, max_speed_mps)
        values = dict(
            tick_s=tick,
            interval_bound_s=128 * tick,
            broadcast_period_s=2 * tick,
            table_timeout_s=512 * tick,
            disperse_period_s=8 * tick,
        )
        values.update(changes)
        return cls(**values)


# --- the update rules, as pure functions ------------------------------------------------------


def clip_speed(v: np.ndarray, max_speed: float) -> np.ndarray:
    """Scale every velocity (last axis) faster than `max_speed` down to it, keeping its direction."""
    v = np.asarray(v, dtype=float)
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    return v * np.where(speed > max_speed, max_speed / np.where(speed > 0, speed, 1.0), 1.0)


def pso_draws(seed: int, robot: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """r_p and r_g (one per axis) of `robot`'s PSO update at `step`."""
    r = np.random.default_rng([seed, PSO_STREAM, robot, step]).random(4)
    return r[:2], r[2:]


def pso_velocity(
    v: np.ndarray,
    x: np.ndarray,
    p: np.ndarray,
    g: np.ndarray,
    r_p: np.ndarray,
    r_g: np.ndarray,
    params: HybridPSOParams,
    max_speed: float,
) -> np.ndarray:
    """The PSO velocity update, clipped to the speed limit; a NaN best contributes no pull."""
    v, x, p, g = (np.asarray(a, dtype=float) for a in (v, x, p, g))
    inertia = params.omega * v if params.omega_mode == "multiply" else params.omega + v
    pull_p = np.where(np.isnan(p), 0.0, params.c_p * np.asarray(r_p) * (p - x))
    pull_g = np.where(np.isnan(g), 0.0, params.c_g * np.asarray(r_g) * (g - x))
    return clip_speed(inertia + (pull_p + pull_g) / params.tick_s, max_speed)


def reflect(x: np.ndarray, v: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Fold positions back into [0, size] as a mirror would; an odd number of reflections flips
    that component of the velocity."""
    x = np.asarray(x, dtype=float)
    folds = np.floor(x / size)
    rest = x - folds * size
    odd = (folds % 2) != 0
    return np.where(odd, size - rest, rest), np.where(odd, -np.asarray(v, dtype=float), v)


def disperse_angles(seed: int, step: int, n_robots: int) -> np.ndarray:
    """Every robot's random heading (radians) for a dispersion update at `step`; robot i uses entry i."""
    return np.random.default_rng([seed, DISPERSE_STREAM, step]).uniform(0.0, 2 * np.pi, size=n_robots)


def update_interval_steps(step, step_p, step_g, bound_steps: int):
    """Steps to the next PSO update: max(1, min(t - t_p, t - t_g, T))."""
    return np.maximum(1, np.minimum(np.minimum(np.subtract(step, step_p), np.subtract(step, step_g)), bound_steps))


def lennard_jones_weight(distance: np.ndarray, sigma: float) -> np.ndarray:
    """(sigma/d)^6 - (sigma/d)^3: positive (push away) below sigma, zero at it, negative beyond."""
    ratio = sigma / np.asarray(distance, dtype=float)
    return ratio**6 - ratio**3


# --- the swarm ---------------------------------------------------------------------------------


class HybridPSOSwarm:
    """Every robot's state as arrays, one row per robot; `advance()` runs one step of dT."""

    def __init__(self, scenario: Scenario, params: HybridPSOParams = HybridPSOParams(), world: World | None = None):
        check_faults(scenario)
        self.scenario = scenario
        self.params = params
        self.world = World(scenario) if world is None else world
        n = scenario.robots.count
        self.n = n
        self.size = scenario.world.size_m
        self.dt = scenario.run.dt_s
        self.max_speed = scenario.robots.max_speed_mps
        self.radius = scenario.robots.radius_m
        self.sensor_radius = scenario.world.sensor_radius_m
        self.comm_radius = scenario.radio.comm_radius_m
        self.seed = scenario.scenario.seed
        self.threshold = scenario.world.source_threshold
        self.truth = self.world.truth
        self.centres = self.world.centres
        self.radio = Radio(self.comm_radius, scenario.faults.alpha, n, self.seed)
        self.measure_every = self.steps(scenario.information.period_s)
        self.broadcast_every = self.steps(params.broadcast_period_s)
        self.bound_steps = self.steps(params.interval_bound_s)
        self.timeout_steps = self.steps(params.table_timeout_s)
        self.disperse_every = self.steps(params.disperse_period_s)

        self.step = 0
        self.x = np.array(self.world.positions, dtype=float)
        self.spread_target = np.zeros((n, 2))
        self.v = np.zeros((n, 2))
        for i in range(n):
            rng = np.random.default_rng([self.seed, INIT_STREAM, i])
            self.spread_target[i] = rng.uniform(0.0, self.size, size=2)
            heading, speed = rng.uniform(0.0, 2 * np.pi), rng.uniform(0.0, self.max_speed)
            self.v[i] = speed * np.array([np.cos(heading), np.sin(heading)])
        self.state = np.full(n, SPREAD, dtype=np.int8)
        self.arrived = np.zeros(n, dtype=bool)
        self.decided_step = np.full(n, -1, dtype=np.int64)
        self.next_update = np.zeros(n, dtype=np.int64)

        self.p_cell = np.full(n, -1, dtype=np.int64)
        self.p_val = np.full(n, np.inf)
        self.g_cell = np.full(n, -1, dtype=np.int64)
        self.g_val = np.full(n, np.inf)
        self.step_p = np.zeros(n, dtype=np.int64)
        self.step_g = np.zeros(n, dtype=np.int64)
        self.known = np.zeros((n, self.truth.size), dtype=bool)

        # table[i, j]: what robot i last heard of robot j (directly or relayed)
        self.table_step = np.full((n, n), NEVER, dtype=np.int64)
        self.table_val = np.full((n, n), np.inf)
        self.table_cell = np.full((n, n), -1, dtype=np.int64)
        self.table_pos = np.zeros((n, n, 2))
        self.table_direct = np.zeros((n, n), dtype=bool)

        self.messages_sent = np.zeros(n, dtype=np.int64)
        self.deliveries = np.zeros(n, dtype=np.int64)
        self.messages_withheld = np.zeros(n, dtype=np.int64)
        self.bytes_sent = np.zeros(n, dtype=np.int64)

    def steps(self, seconds: float) -> int:
        return max(1, int(round(seconds / self.dt)))

    @property
    def time_s(self) -> float:
        return round(self.step * self.dt, 10)

    def cell_position(self, cells: np.ndarray) -> np.ndarray:
        """Centres of the cells; NaN where there is no cell (-1)."""
        cells = np.asarray(cells)
        return np.where((cells >= 0)[..., None], self.centres[np.maximum(cells, 0)], np.nan)

    def beliefs(self) -> tuple[np.ndarray, np.ndarray]:
        """psi and zeta of every robot, shape (n_robots, n_cells), for the metrics (`BeliefFigures.of`)."""
        return np.where(self.known, self.truth, 1.0), self.known.astype(float)

    # one step ---------------------------------------------------------------------------------

    def advance(self) -> None:
        """Sense, prune, communicate, change state, steer, move; then the clock moves on by dT."""
        active = np.ones(self.n, dtype=bool)
        active[self.radio.failing(self.step)] = False
        if self.step % self.measure_every == 0:
            self.measure()
        self.prune()
        if self.step % self.broadcast_every == 0:
            self.communicate(active)
        self.transition()
        self.steer()
        self.move()
        self.step += 1

    def measure(self) -> None:
        """Perfect sensing of every cell whose centre is within r_S, by every robot (a radio
        failure does not blind it)."""
        delta = self.x[:, None, :] - self.centres[None, :, :]
        within = (np.einsum("nmi,nmi->nm", delta, delta) <= self.sensor_radius**2)
        self.known |= within
        values = np.where(within, self.truth[None, :], np.inf)
        cell = values.argmin(axis=1)
        value = values[np.arange(self.n), cell]
        self.observe(np.isfinite(value), cell, value)

    def observe(self, mask: np.ndarray, cell: np.ndarray, value: np.ndarray) -> None:
        """Each masked robot's best own sample of this step: its personal and group best."""
        mask = np.asarray(mask, dtype=bool)
        personal = mask & (value <= self.g_val) & (value < self.p_val)
        self.p_cell[personal] = cell[personal]
        self.p_val[personal] = value[personal]
        self.step_p[personal] = self.step
        group = mask & (value < self.g_val)
        self.g_cell[group] = cell[group]
        self.g_val[group] = value[group]
        self.step_g[group] = self.step
        self.known[np.flatnonzero(mask), cell[mask]] = True

    def prune(self) -> None:
        """Forget table entries older than the timeout (the bests they gave are kept)."""
        expired = self.table_step <= self.step - self.timeout_steps
        self.table_step[expired] = NEVER
        self.table_direct[expired] = False

    def communicate(self, active: np.ndarray) -> None:
        """Every active robot with a best broadcasts; every active robot in range receives."""
        n, k = self.n, self.step
        idx = np.arange(n)
        knows = self.g_cell >= 0
        sends = active & knows
        self.messages_withheld += ~active & knows
        if not sends.any():
            return
        entries = (self.table_step > NEVER).sum(axis=1)
        self.messages_sent += sends
        self.bytes_sent += np.where(sends, BYTES_PER_NUMBER * NUMBERS_PER_ENTRY * (1 + entries), 0)
        # reach[receiver, sender], by the positions at send time
        receiver, sender = pairs_within(self.x, self.x, self.radio.comm_radius_m)
        reach = np.zeros((n, n), dtype=bool)
        reach[receiver, sender] = True
        reach &= active[:, None] & sends[None, :]
        reach[idx, idx] = False
        if not reach.any():
            return
        self.deliveries += reach.sum(axis=1)

        # each sender offers its table plus its own entry stamped now; all send before any receives
        out_step = self.table_step.copy()
        out_step[idx, idx] = k
        # per (receiver, entry): the newest stamp offered, and by whom (the lowest id on a tie),
        # packed as stamp * n + (n - 1 - sender) so that one max finds both
        key = out_step * n + (n - 1 - idx)[:, None]
        best = np.where(reach[:, :, None], key[None, :, :], NEVER * n).max(axis=1)
        newest = best // n
        via = n - 1 - (best - newest * n)
        newer = newest > self.table_step
        newer[idx, idx] = False
        rows, cols = np.nonzero(newer)
        source = via[rows, cols]
        own = source == cols
        cell = np.where(own, self.g_cell[source], self.table_cell[source, cols])
        self.table_val[rows, cols] = np.where(own, self.g_val[source], self.table_val[source, cols])
        self.table_pos[rows, cols] = np.where(own[:, None], self.x[source], self.table_pos[source, cols])
        self.table_cell[rows, cols] = cell
        self.table_step[rows, cols] = newest[rows, cols]
        self.table_direct[rows, cols] = own
        self.known[rows, cell] = True

        # A sender's group best is at or below every entry of its table (it took them all into
        # account when it heard them), so the best a receiver can hear is a sender's own best.
        heard = np.where(reach, self.g_val[None, :], np.inf)
        best = heard.argmin(axis=1)
        value = heard[idx, best]
        better = value < self.g_val
        self.g_val[better] = value[better]
        self.g_cell[better] = self.g_cell[best[better]]
        self.step_g[better] = k

    def transition(self) -> None:
        """SPREAD -> DO_PSO on arrival or on knowing a value below psi*; DO_PSO -> DECIDED below it."""
        start = (self.state == SPREAD) & (self.arrived | (self.g_val < self.threshold))
        self.state[start] = DO_PSO
        self.next_update[start] = self.step
        decide = (self.state == DO_PSO) & (self.g_val < self.threshold)
        self.state[decide] = DECIDED
        self.decided_step[decide] = self.step

    def steer(self) -> None:
        """New velocities for the robots whose PSO update or dispersion update is due."""
        k = self.step
        due = np.flatnonzero((self.state == DO_PSO) & (self.next_update <= k))
        if due.size:
            draws = np.array([np.concatenate(pso_draws(self.seed, int(i), k)) for i in due])
            self.v[due] = pso_velocity(
                self.v[due], self.x[due], self.cell_position(self.p_cell[due]), self.cell_position(self.g_cell[due]),
                draws[:, :2], draws[:, 2:], self.params, self.max_speed,
            )
            self.next_update[due] = k + update_interval_steps(k, self.step_p[due], self.step_g[due], self.bound_steps)
        if k % self.disperse_every == 0:
            due = np.flatnonzero(self.state == DECIDED)
            if due.size:
                self.v[due] = self.disperse_velocity(due)

    def disperse_velocity(self, robots: np.ndarray) -> np.ndarray:
        """V_max along the current heading plus the neighbours' Lennard-Jones push (or a random
        nudge when no neighbour was heard during the last dispersion period)."""
        p = self.params
        near = self.table_direct[robots] & (self.table_step[robots] >= self.step - self.disperse_every)
        away = self.x[robots, None, :] - self.table_pos[robots]
        distance = np.linalg.norm(away, axis=-1)
        sigma = p.disperse_distance * self.comm_radius
        weight = np.where(near, lennard_jones_weight(np.maximum(distance, 2 * self.radius), sigma), 0.0)
        direction = away / np.where(distance > 0, distance, 1.0)[..., None]
        push = (weight[..., None] * direction).sum(axis=1)
        speed = np.linalg.norm(self.v[robots], axis=-1, keepdims=True)
        heading = self.v[robots] / np.where(speed > 0, speed, 1.0)
        isolated = ~near.any(axis=1)
        wanted = heading + p.repulsion_gain * push
        norm = np.linalg.norm(wanted, axis=-1, keepdims=True)
        if isolated.any() or np.any(norm <= 1e-12):
            angles = disperse_angles(self.seed, self.step, self.n)[robots]
            nudge = np.column_stack([np.cos(angles), np.sin(angles)])
            wanted = np.where(isolated[:, None], heading + p.isolated_jitter * nudge, wanted)
            norm = np.linalg.norm(wanted, axis=-1, keepdims=True)
            wanted = np.where(norm > 1e-12, wanted, nudge)
            norm = np.linalg.norm(wanted, axis=-1, keepdims=True)
        return self.max_speed * wanted / norm

    def move(self) -> None:
        """SPREAD walks straight to its target at V_max; the others fly at v, reflected at the walls."""
        spreading = (self.state == SPREAD)[:, None]
        delta = self.spread_target - self.x
        distance = np.linalg.norm(delta, axis=-1, keepdims=True)
        reach = self.max_speed * self.dt
        arrive = distance <= reach
        walked = self.x + delta * np.where(arrive, 1.0, reach / np.where(distance > 0, distance, 1.0))
        flown, turned = reflect(self.x + self.v * self.dt, self.v, self.size)
        self.arrived = (spreading & arrive)[:, 0]
        self.x = np.where(spreading, walked, flown)
        self.v = np.where(spreading, self.v, turned)


# --- the runner --------------------------------------------------------------------------------


def check_faults(scenario: Scenario) -> None:
    """The baseline models the paper's communication failure (alpha) only; refuse any other
    fault rather than run as if it were not there."""
    for field in dataclasses.fields(FaultParams):
        value = getattr(scenario.faults, field.name)
        if field.name != "alpha" and value != field.default:
            raise ScenarioError(
                scenario.source, f"faults.{field.name}", value, "its default with --method hybrid-pso",
                f"faults.{field.name} = {value} does not apply to the Hybrid PSO baseline, which models communication failure"
                " by faults.alpha only: leave it out, or run it with --method gbp",
            )


def run_hybrid_pso(
    scenario: Scenario,
    params: HybridPSOParams = HybridPSOParams(),
    progress: Callable[[float, Sample], None] | None = None,
) -> RunResult:
    """Run the baseline to the scenario's duration (or until every robot found the source, if asked).

    `progress(simulated_seconds, latest_sample)` is called after every metric sample, as by
    `sim.run.runner.run_scenario`.
    """
    started = time.perf_counter()
    swarm = HybridPSOSwarm(scenario, params)
    robots = np.arange(scenario.robots.count)  # none is ever lost
    metrics = Metrics(2.0 * scenario.robots.radius_m, robots.size, scenario.run.dt_s, scenario.robots.max_speed_mps)
    dt = scenario.run.dt_s
    n_steps, sample_every = schedule(scenario)
    seeking = scenario.scenario.task == "source_seeking"
    trajectories = [swarm.x.copy()]
    metrics.track(robots, swarm.x)
    threshold = scenario.world.source_threshold
    metrics.sample(0.0, BeliefFigures.of(robots, *swarm.beliefs(), swarm.truth, threshold))
    steps_run = 0
    step_ends = [time.perf_counter()]
    for step in range(n_steps):
        swarm.advance()
        step_ends.append(time.perf_counter())
        steps_run = step + 1
        trajectories.append(swarm.x.copy())
        metrics.track(robots, swarm.x)
        if steps_run % sample_every == 0 or steps_run == n_steps:
            latest = metrics.sample(round(steps_run * dt, 10), BeliefFigures.of(robots, *swarm.beliefs(), swarm.truth, threshold))
            if progress is not None:
                progress(steps_run * dt, latest)
            if seeking and scenario.run.stop_when_done and latest.found_fraction >= 1.0:
                break
    wall = time.perf_counter() - started
    summary = _summary(scenario, params, metrics, swarm, steps_run * dt, wall, seeking, step_ends)
    return RunResult(summary, metrics.samples, np.array(trajectories), swarm.world.image)


def _summary(scenario: Scenario, params: HybridPSOParams, metrics: Metrics, swarm: HybridPSOSwarm,
             simulated: float, wall: float, seeking: bool, step_ends: list[float]) -> dict:
    """The keys of the GBP runner's summary (`sim.run.recorder.Recorder._summary`), so tables mix both."""
    n = scenario.robots.count
    common = common_summary(scenario, METHOD, metrics, simulated, wall, seeking, step_ends)
    return {
        **common,
        "scenario": {**common["scenario"], LAYER: dataclasses.asdict(params)},
        "time_by_layer_s": {},  # the baseline has no GBP layers to time
        "peak_rss_mib": peak_rss_kib() / 1024.0,
        "peak_rss_mib_by_process": {"launcher": peak_rss_kib() / 1024.0},
        "compile_s": 0.0,  # nothing compiled
        "robots_lost": [],
        "messages_sent": int(swarm.messages_sent.sum()),
        "bytes_sent": int(swarm.bytes_sent.sum()),
        "bytes_sent_per_robot_by_layer": {LAYER: int(swarm.bytes_sent.sum()) / n},
        "information_bytes_per_robot_s": None,  # the baseline has no Information layer
        "messages_withheld": int(swarm.messages_withheld.sum()),
        "deliveries": int(swarm.deliveries.sum()),
        "deliveries_dropped": 0,  # no injected loss reaches the baseline's broadcasts
        "late_rounds_fraction": None,  # lockstep: nothing is late
        "waited_rounds_fraction": None,
        "longest_late_s": None,
        "longest_lead_s": None,
        "messages_rejected": 0,
        "records_rejected": {"telemetry": 0, "clock": 0},
        "stopped_by_other_clock": False,
        "unreported_step_s": None,
        "non_finite_messages": 0,
        "complete": True,
    }
