"""Planning layer P (gbpplanner): a smooth, collision-free path towards the goal.

States [x, y, vx, vy] at increasingly spaced times over the horizon. The current state has a
very strong prior at where the robot is; the horizon state a prior that walks towards the goal
at V_max. Dynamics factors chain consecutive states; collision factors tie same-index future
states of connected robots.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..config import PlanningParams
from ..gbp.factors import DistanceFactor, DynamicsFactor
from ..gbp.graph import KEY_BITS, InterRobotRows, pair_of, row_key, sorted_lookup, split_key
from ..gbp.kernels import PairwisePotential, compiled, information_from_moments
from .shared import Outgoing, to_every_recipient

if TYPE_CHECKING:
    from ..messages import RoundMessages

NAME = "planning"
DIM = 4
# Intermediate states have no prior of their own in gbpplanner; this one only keeps a belief
# invertible before the dynamics messages arrive (precision 1e-6 against ~1e4 and more).
FREE_STATE_SIGMA = 1e3


class KnownRobots:
    """What the members of a process know of the other robots: one entry per (member, robot)
    heard within the last `PlanningParams.hold_rounds` rounds, sorted by their `pair_key`, with
    the rounds since the member last heard it and where it was then. Entries are those of
    robots heard lately, so they grow with the robots of the process, not with every id."""

    def __init__(self):
        self.key = np.zeros(0, dtype=np.int64)
        self.rounds = np.zeros(0, dtype=np.int64)
        self.position = np.zeros((0, 2))

    def _keep(self, kept: np.ndarray) -> None:
        self.key, self.rounds, self.position = self.key[kept], self.rounds[kept], self.position[kept]

    def forget(self, robot: int) -> None:
        """Everything `robot` knew."""
        self._keep(split_key(self.key)[0] != robot)

    def hear(self, robots: np.ndarray, heard_by: np.ndarray, heard: np.ndarray, where: np.ndarray, hold_rounds: int) -> None:
        """Each member in `robots` is one round more silent to every robot it knew, forgetting
        those silent for more than `hold_rounds`; then member `heard_by[p]` heard `heard[p]`
        at `where[p]`."""
        member = sorted_lookup(np.sort(robots), split_key(self.key)[0])[0]
        self.rounds[member] += 1
        self._keep(~member | (self.rounds <= hold_rounds))
        key = row_key(heard_by, heard, 0)
        order = np.argsort(key)
        key, where = key[order], where[order]
        found, at = sorted_lookup(self.key, key)
        self.rounds[at[found]] = 0
        self.position[at[found]] = where[found]
        before = np.searchsorted(self.key, key[~found])
        self.key = np.insert(self.key, before, key[~found])
        self.rounds = np.insert(self.rounds, before, 0)
        self.position = np.insert(self.position, before, where[~found], axis=0)

    def of(self, robots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(entries, counts): the entries of each of `robots` in turn, in id order, and how many
        each has."""
        low = np.searchsorted(self.key, robots << (2 * KEY_BITS))
        high = np.searchsorted(self.key, (robots + 1) << (2 * KEY_BITS))
        counts = high - low
        starts = np.repeat(low - np.cumsum(counts) + counts, counts)
        return starts + np.arange(counts.sum()), counts


def lookahead_steps(horizon_steps: int, multiple: int) -> list[int]:
    """gbpplanner's increasingly spaced state times, in units of T0, ending at the horizon."""
    sections = 1 + int(0.5 * (-1 + np.sqrt(1 + 8 * horizon_steps / multiple)))
    steps = []
    for i in range(multiple * (sections + 1)):
        section = i // multiple
        step = int((i - section * multiple + multiple / 2.0 * section) * (section + 1))
        if step >= horizon_steps:
            steps.append(horizon_steps)
            break
        steps.append(step)
    return steps


def state_times(params: PlanningParams, radius_m: float, max_speed_mps: float) -> np.ndarray:
    """Times of the planned states in seconds: multiples of T0 = (r_R / 2) / V_max."""
    t0 = (radius_m / 2.0) / max_speed_mps
    horizon_steps = max(1, int(round(params.horizon_s / t0)))
    return np.array(lookahead_steps(horizon_steps, params.lookahead_multiple)) * t0


class PlanningLayers:
    """The Planning layers of the robots of one process in process-wide arrays: priors,
    dynamics messages and beliefs, (robots, states, ...), each robot's horizon state, and one
    table of collision rows (`InterRobotRows`, one per (owner, neighbour, state)), and each
    robot's held plans. A robot is an index into them; each operation takes the robots it is
    for, so the robots due together are computed together, each getting the numbers it would
    alone.

    Every robot's dynamics factors are the same (the same state times), so their potential is
    laid out once for the solve (`PairwisePotential`); h is linear with z = 0, so it is the
    same at every linearisation point."""

    def __init__(self, params: PlanningParams, radius_m: float, max_speed_mps: float, dt_s: float, n_robots: int):
        self.kernels = compiled(f"{__package__}.planning_kernels")
        self.params = params
        self.max_speed = max_speed_mps
        self.dt = dt_s
        self.times = state_times(params, radius_m, max_speed_mps)
        k = self.times.size
        self.future = np.arange(1, k, dtype=np.int64)
        self.dynamics_pairs = np.column_stack([np.arange(k - 1), np.arange(1, k)])
        self.dynamics = DynamicsFactor(np.diff(self.times), params.sigma_dynamics)
        self.dynamics_potential = PairwisePotential(*self.dynamics.potential(np.zeros((k - 1, 2 * DIM))))
        self.collision = DistanceFactor(DIM, params.safety_factor * radius_m, params.sigma_collision)
        reach = 2.0 * (2.0 * max_speed_mps * self.times[-1]) + self.collision.threshold
        self.reach_squared = float(reach**2)
        self.prior_eta = np.zeros((n_robots, k, DIM))
        self.prior_lam = np.zeros((n_robots, k, DIM, DIM))
        self.dynamics_eta = np.zeros((n_robots, k - 1, 2, DIM))
        self.dynamics_lam = np.zeros((n_robots, k - 1, 2, DIM, DIM))
        self.eta = np.zeros((n_robots, k, DIM))
        self.lam = np.zeros((n_robots, k, DIM, DIM))
        self.mean = np.zeros((n_robots, k, DIM))
        self.horizon = np.zeros((n_robots, DIM))
        self.non_finite = np.zeros(n_robots, dtype=np.int64)
        self.rows = InterRobotRows(self.collision)
        self.known = KnownRobots()
        # Each robot's advances so far, and the plans it holds of silent neighbours, by id.
        self.advances = np.zeros(n_robots, dtype=np.int64)
        self.held_plans: list[dict[int, HeldPlan]] = [{} for _ in range(n_robots)]
        # The age in seconds of the oldest plan of a neighbour each robot's rows hold (held or
        # late, moved on in time), as of its last receive (`advance` slows down by it).
        self.plan_age_s = np.zeros(n_robots)

    def _at(self, robots: list[int]) -> slice | np.ndarray:
        """The rows of `robots`: a slice when they are every robot in order (no copies)."""
        if robots == list(range(len(self.non_finite))):
            return slice(None)
        return np.array(robots, dtype=np.int64)

    def reset(self, robot: int, start: np.ndarray) -> None:
        """The robot's rows as new, standing still at `start`, every state there."""
        self.advances[robot] = 0
        self.held_plans[robot] = {}
        self.plan_age_s[robot] = 0.0
        state = np.tile(np.concatenate([start, [0.0, 0.0]]), (self.times.size, 1))
        self.prior_eta[robot], self.prior_lam[robot] = information_from_moments(state, FREE_STATE_SIGMA)
        self.dynamics_eta[robot] = 0.0
        self.dynamics_lam[robot] = 0.0
        self.non_finite[robot] = 0
        self.known.forget(robot)
        self.rows.keep(self.rows.owner != robot)
        at = np.array([robot])
        self._set_end_priors(at, state[:1], state[-1:])
        self._beliefs(at, self._collision_rows(at))

    def iterate(self, robots: list[int]) -> None:
        """One GBP iteration of the robots' layers: the dynamics and collision messages, then
        the beliefs."""
        at = self._at(robots)
        potential = self.dynamics_potential
        compiled().chain_messages(
            self._robots(at), self.eta, self.lam, self.dynamics_eta, self.dynamics_lam, potential.own_eta, potential.own_lam,
            potential.other_eta, potential.other_lam, potential.cross, self.non_finite,
        )
        rows = self._collision_rows(at)
        self.non_finite += self.rows.update(rows, self.mean)
        self._beliefs(at, rows)

    def _robots(self, at: slice | np.ndarray) -> np.ndarray:
        """The robots `at` as indices."""
        return np.arange(len(self.non_finite), dtype=np.int64) if isinstance(at, slice) else at

    def _collision_rows(self, at: slice | np.ndarray) -> slice | np.ndarray:
        """The collision rows of the robots `at`: a slice for every robot, else a mask."""
        return slice(None) if isinstance(at, slice) else self.rows.of(at, len(self.non_finite))

    def advance(self, robots: list[int], goals: np.ndarray) -> np.ndarray:
        """Move each robot one dT along its plan and walk its horizon towards its goal (`goals`
        (n, 2)) at V_max, stopping on the goal once within one step of it; returns the new
        current states (n, 4). Row by row the arithmetic of a robot alone, so each gets the
        numbers an advance of its own would give.

        The horizon walks from where its prior was, not from its belief: the belief lags behind
        the plan and would make the horizon overshoot and oscillate about the goal. It never
        runs further ahead of the robot than V_max * T_H, so a blocked robot's plan stays
        reachable. A robot acting on an old plan of a neighbour walks slower (`speed_factor`)."""
        at = self._at(robots)
        factor = self.speed_factor(self.plan_age_s[at])
        plans = self.mean[at][:, :2]
        current = plans[:, 0] + (plans[:, 1] - plans[:, 0]) * (factor * self.dt)[:, None] / self.times[1]
        current[:, 2:] *= factor[:, None]
        horizon = self.horizon[at][:, :2]
        offset = goals - horizon
        distance = np.hypot(offset[:, 0], offset[:, 1])
        speed = self.max_speed * factor
        walking = distance > speed * self.dt
        velocity = np.zeros_like(offset)
        np.divide(offset, distance[:, None], out=velocity, where=walking[:, None])
        velocity *= speed[:, None]
        target = np.empty((len(robots), DIM))
        target[:, :2] = np.where(walking[:, None], horizon + velocity * self.dt, goals)
        target[:, 2:] = velocity
        furthest = speed * self.times[-1]
        lead = target[:, :2] - current[:, :2]
        lead_distance = np.hypot(lead[:, 0], lead[:, 1])
        ahead = lead_distance > furthest
        target[ahead, :2] = current[ahead, :2] + lead[ahead] * (furthest[ahead] / lead_distance[ahead])[:, None]
        self._set_end_priors(at, current, target)
        self.advances[at] += 1
        self._beliefs(at, self._collision_rows(at))
        return current

    def speed_factor(self, plan_age_s: np.ndarray) -> np.ndarray:
        """The fraction of V_max a robot walks at when the oldest plan of a neighbour it holds
        is `plan_age_s` old: all of it up to a step (a plan of the round before, or one round
        lost), then less, linearly, to none at T_H: a plan moved on by the horizon's length or
        more says little of where its robot is, so being late, or unheard, costs time, not a
        contact."""
        horizon = self.times[-1]
        if horizon <= self.dt:
            return (plan_age_s <= self.dt).astype(float)
        return np.clip((horizon - plan_age_s) / (horizon - self.dt), 0.0, 1.0)

    def outgoing(self, robots: list[int], recipients: list[np.ndarray]) -> list[Outgoing]:
        """Each robot's message (variables, means, carried, eta, lam) to its `recipients`
        (sorted ids, at least one): every future state, to every recipient, its belief less
        what the robot's collision row with that recipient last sent it (the whole belief
        where there is no row), for all the robots at once (`InterRobotRows.to_recipients`)."""
        future = self.future
        n = len(future)
        counts = [len(to) for to in recipients]
        owner = np.repeat(np.array(robots, dtype=np.int64), counts)
        eta, lam = self.rows.to_recipients(owner, np.concatenate(recipients), self.eta, self.lam, int(future[0]))
        mean_future = self.mean[self._at(robots)][:, future]
        ends = np.cumsum(counts).tolist()
        return [
            to_every_recipient(future, mean_future[index], eta[(end - count) * n : end * n], lam[(end - count) * n : end * n])
            for index, (count, end) in enumerate(zip(counts, ends))
        ]

    def receive(
        self, robot_list: list[int], round_messages: RoundMessages, neighbours: list[np.ndarray], positions: list[np.ndarray],
    ) -> None:
        """Load the neighbours' plans (the robots' `round_messages`) into the collision rows of
        the robots `robot_list`, each with the neighbours it heard this round on any layer, at
        `positions`, one computation over every (robot, message) pair: first
        every robot notes who it heard where (`_hear`);
        then the table changes once for all of them, and held plans move on.

        Under message loss a robot is often not heard for a round or two; it stays known for
        `PlanningParams.hold_rounds` rounds (deleting it at once let robots collide):
        - it is still addressed (`recipients`), at its last known position, so that a plan of
          this robot still reaches it if its own messages are the ones lost;
        - its collision factors keep its last plan, moved on in time as it would have followed
          it (`HeldPlan.at`): a plan left where it was sent lags the robot by V_max per second.
        A neighbour within reach whose plan came addressed to others only has not heard this
        robot for a while: its rows are held likewise. A neighbour that left this robot out for
        being beyond reach, or addressed it with nothing, loses its rows at once, as does one
        not heard and not held; one whose message brings rows has them replaced."""
        table = self.rows
        robots = np.array(robot_list, dtype=np.int64)
        self.plan_age_s[robots] = 0.0
        self._hear(robots, neighbours, positions)
        places, sender, addressed = round_messages.places, round_messages.sender, round_messages.addressed
        receiver = robots[places]
        has_rows = np.bincount(table.owner, minlength=len(self.non_finite))[robots] > 0
        # A member with no rows to whom no message is addressed (most rounds of a robot with
        # nobody near) is done: every held plan of it is empty (a held neighbour gains no rows).
        taking = has_rows | (np.bincount(places[addressed], minlength=len(robots)) > 0)
        for robot in itertools.compress(robot_list, ~taking):
            self.held_plans[robot].clear()
        if not taking.any():
            return
        active = np.zeros(len(self.non_finite), dtype=bool)
        active[robots[taking]] = True
        unaddressed = np.flatnonzero(~addressed & active[receiver])
        within = self.within_reach(self.mean[receiver[unaddressed], 0, :2], round_messages.position[unaddressed])
        deaf, beyond = unaddressed[within], unaddressed[~within]
        known = self.known
        held = np.union1d(known.key[known.rounds > 0], row_key(receiver[deaf], sender[deaf], 0))
        held_low = np.searchsorted(held, robots << (2 * KEY_BITS)).tolist()
        held_high = np.searchsorted(held, (robots + 1) << (2 * KEY_BITS)).tolist()
        for robot, takes, low, high in zip(robot_list, taking.tolist(), held_low, held_high):
            if takes and (high > low or self.held_plans[robot]):
                self._hold_plans(robot, set(split_key(held[low:high])[1].tolist()))
        dropped = row_key(np.concatenate([receiver[beyond], receiver[addressed]]), np.concatenate([sender[beyond], sender[addressed]]), 0)
        pair = pair_of(table.key)
        kept = ~active[table.owner] | (sorted_lookup(known.key, pair)[0] & ~sorted_lookup(np.unique(dropped), pair)[0])
        table.replace(kept, *round_messages.remote_sides(robots, taking, DIM))
        self._move_old_plans(robots, taking, round_messages)
        for robot in itertools.compress(robot_list, taking):
            self._move_held_plans(robot)

    def _move_old_plans(self, robots: np.ndarray, taking: np.ndarray, round_messages: RoundMessages) -> None:
        """A plan that came steps late (a real-time robot fell behind, or messages were
        delayed) moves on in time to now, as a held plan does (`HeldPlan.at`); one from a
        sender steps ahead moves back. A plan of the round before, as every lockstep take
        brings, stays as it came."""
        steps_old = round_messages.steps_old
        if not steps_old.any():
            return
        table = self.rows
        n_messages = len(steps_old)
        pairs = np.unique(round_messages.places * n_messages + round_messages.message)
        place, message_of = pairs // n_messages, pairs % n_messages
        moving = (steps_old[message_of] != 0) & taking[place]
        for robot, message in zip(robots[place[moving]].tolist(), message_of[moving].tolist()):
            rows = table.run(robot, int(round_messages.sender_of[message]))
            if rows.stop == rows.start:
                continue
            elapsed = float(steps_old[message]) * self.dt
            plan = HeldPlan(0, self.times[table.variable[rows]], table.remote_eta[rows], table.remote_lam[rows], table.remote_mean[rows])
            table.remote_eta[rows], table.remote_mean[rows] = plan.at(elapsed)
            self._note_age(robot, rows, elapsed)

    def _note_age(self, robot: int, rows: slice, elapsed_s: float) -> None:
        """The robot acts on a neighbour's plan `elapsed_s` old, in its collision rows `rows`
        (moved on): it counts to the robot's `plan_age_s` if the neighbour could be within r_s
        of it for all that plan says, each planned state being up to 2 V_max `elapsed_s` off."""
        table = self.rows
        offset = table.remote_mean[rows, :2] - self.mean[robot, table.variable[rows], :2]
        closest = float(np.hypot(offset[:, 0], offset[:, 1]).min())
        if closest <= self.collision.threshold + 2.0 * self.max_speed * elapsed_s:
            self.plan_age_s[robot] = max(self.plan_age_s[robot], elapsed_s)

    def _hold_plans(self, robot: int, held: set[int]) -> None:
        """The robot's part of `receive` before the rows change: keep the plan of each
        neighbour in `held` as its rows hold it now, if not kept already, and forget those of
        the others."""
        table = self.rows
        plans = self.held_plans[robot]
        for n in held - plans.keys():
            rows = table.run(robot, n)
            plans[n] = HeldPlan(
                int(self.advances[robot]), self.times[table.variable[rows]], table.remote_eta[rows].copy(),
                table.remote_lam[rows].copy(), table.remote_mean[rows].copy(),
            )
        for n in plans.keys() - held:
            del plans[n]

    def _move_held_plans(self, robot: int) -> None:
        """The robot's part of `receive` once the rows have changed: each held neighbour's rows
        take its plan moved on to now (`HeldPlan.at`). A held neighbour gains no rows, so one
        held with none (one out of reach when it fell silent) has none to move."""
        table = self.rows
        advances = int(self.advances[robot])
        for n, plan in self.held_plans[robot].items():
            if not len(plan.times):
                continue
            rows = table.run(robot, n)
            elapsed = (advances - plan.advances) * self.dt
            table.remote_eta[rows], table.remote_mean[rows] = plan.at(elapsed)
            self._note_age(robot, rows, elapsed)

    def _hear(self, robots: np.ndarray, neighbours: list[np.ndarray], positions: list[np.ndarray]) -> None:
        """The members `robots` heard `neighbours` (sorted ids each) at `positions` this round:
        each robot they knew is one round more silent, each heard one is silent for none and
        where it was heard, and a robot silent for more than `hold_rounds` is forgotten."""
        heard_by = np.repeat(robots, [len(heard) for heard in neighbours])
        heard = np.concatenate(neighbours) if neighbours else np.zeros(0, dtype=np.int64)
        where = np.concatenate(positions) if len(heard) else np.zeros((0, 2))
        self.known.hear(robots, heard_by, heard, where, int(self.params.hold_rounds))

    def recipients(self, robot_list: list[int], positions: np.ndarray) -> list[np.ndarray]:
        """Whom each robot's plan goes to from `positions` (n, 2): every robot it still knows
        (`known`) whose last known position is within reach (`within_reach`),
        sorted ids."""
        robots = np.array(robot_list, dtype=np.int64)
        entries, counts = self.known.of(robots)
        near = self.within_reach(np.repeat(positions, counts, axis=0), self.known.position[entries])
        recipient = split_key(self.known.key[entries[near]])[1]
        counts = np.bincount(np.repeat(np.arange(len(robots)), counts)[near], minlength=len(robots))
        return [recipient[end - count : end] for end, count in zip(np.cumsum(counts).tolist(), counts.tolist())]

    def within_reach(self, origins: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Whether a robot whose plan starts at each of `origins` (..., 2) could come within r_s
        of one at each of `points` (..., 2).

        Every planned state stays within about V_max * T_H of its robot, so robots further apart
        than twice that plus r_s share no active collision factor; a factor of two on the reach
        keeps the cut far from where a factor could be active, so leaving the others out changes
        no message. It spares the Planning layer's traffic and rows with far neighbours."""
        offset = points - origins
        return offset[..., 0] * offset[..., 0] + offset[..., 1] * offset[..., 1] <= self.reach_squared

    def _set_end_priors(self, at: slice | np.ndarray, currents: np.ndarray, horizons: np.ndarray) -> None:
        """The priors at the ends of the plans of the rows `at`, from their current and horizon
        states (n, 4): very strong on the current state; on the horizon, `sigma_horizon` on
        position and very strong on velocity."""
        p = self.params
        self.prior_eta[at, 0], self.prior_lam[at, 0] = information_from_moments(currents, p.sigma_fixed)
        sigma = np.array([p.sigma_horizon, p.sigma_horizon, p.sigma_fixed, p.sigma_fixed])
        self.prior_eta[at, -1], self.prior_lam[at, -1] = information_from_moments(horizons, sigma)
        self.horizon[at] = horizons

    def _beliefs(self, at: slice | np.ndarray, rows: slice | np.ndarray) -> None:
        """The beliefs of the robots `at`, whose collision rows are `rows`, from their priors
        and last messages: prior, then dynamics, then collision messages (`chain_beliefs`)."""
        table = self.rows
        self.kernels.chain_beliefs(
            self._robots(at), self.prior_eta, self.prior_lam, self.dynamics_eta, self.dynamics_lam, table.owner[rows],
            table.variable[rows], table.msg_eta[rows], table.msg_lam[rows], self.eta, self.lam, self.mean,
        )


@dataclass(frozen=True)
class HeldPlan:
    """A silent neighbour's last plan as its collision rows held it: the rows' state times,
    remote messages and means, and this robot's `advances` when it was last heard."""

    advances: int
    times: np.ndarray
    eta: np.ndarray
    lam: np.ndarray
    mean: np.ndarray

    def at(self, elapsed_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The rows' (eta, mean) `elapsed_s` later: each state becomes the plan's state that
        much further on, interpolated between the planned states and carried on at the last
        state's velocity past the horizon; each message's mean moves with it, its precision
        stays."""
        if elapsed_s == 0.0 or not len(self.times):
            return self.eta, self.mean
        later = self.times + elapsed_s
        last_time, last = self.times[-1], self.mean[-1]
        mean = np.empty_like(self.mean)
        for axis in range(self.mean.shape[1]):
            mean[:, axis] = np.interp(later, self.times, self.mean[:, axis])
        beyond = later > last_time
        mean[beyond, :2] = last[:2] + np.outer(later[beyond] - last_time, last[2:4])
        mean[beyond, 2:] = last[2:]
        return self.eta + np.einsum("nij,nj->ni", self.lam, mean - self.mean), mean
