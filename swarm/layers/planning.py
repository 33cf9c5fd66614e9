"""Planning layer P (gbpplanner): a smooth, collision-free path towards the goal.

States [x, y, vx, vy] at increasingly spaced times over the horizon. The current state has a
very strong prior at where the robot is; the horizon state a prior that walks towards the goal
at V_max. Dynamics factors chain consecutive states; collision factors tie same-index future
states of connected robots.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transport.codec import LayerMessage

from ..config import PlanningParams
from ..gbp.factors import DistanceFactor, DynamicsFactor
from ..gbp.graph import Beliefs, FactorStack, InterRobotStack, update_inter_together, update_together
from ..gbp.kernels import information_from_moments, means
from .shared import receive_messages, to_every_recipient

NAME = "planning"
DIM = 4
# Intermediate states have no prior of their own in gbpplanner; this one only keeps a belief
# invertible before the dynamics messages arrive (precision 1e-6 against ~1e4 and more).
FREE_STATE_SIGMA = 1e3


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


class PlanningLayer:
    def __init__(
        self,
        params: PlanningParams,
        radius_m: float,
        max_speed_mps: float,
        dt_s: float,
        start: np.ndarray,
    ):
        self.params = params
        self.max_speed = max_speed_mps
        self.dt = dt_s
        self.times = state_times(params, radius_m, max_speed_mps)
        k = self.times.size
        self.future = np.arange(1, k, dtype=np.int64)
        pairs = np.column_stack([np.arange(k - 1), np.arange(1, k)])
        self.dynamics = FactorStack(DynamicsFactor(np.diff(self.times), params.sigma_dynamics), pairs)
        self.collision = InterRobotStack(
            DistanceFactor(DIM, params.safety_factor * radius_m, params.sigma_collision)
        )
        reach = 2.0 * (2.0 * max_speed_mps * self.times[-1]) + self.collision.kind.threshold
        self._reach_squared = float(reach**2)
        state = np.tile(np.concatenate([start, [0.0, 0.0]]), (k, 1))
        self.prior_eta, self.prior_lam = information_from_moments(state, FREE_STATE_SIGMA)
        set_end_priors([self], state[:1], state[-1:])
        self.non_finite = 0
        self.silent_rounds: dict[int, int] = {}
        self.last_position: dict[int, list[float]] = {}
        self.advances = 0
        self.held_plans: dict[int, HeldPlan] = {}
        beliefs_together([self])

    def within_reach(self, position: np.ndarray, ids: list[int], points: list[list[float]]) -> np.ndarray:
        """The robots `ids` at `points` ([x, y] each) whose plans could come within r_s of this
        robot's, sorted as given.

        Every planned state stays within about V_max * T_H of its robot, so robots further apart
        than twice that plus r_s share no active collision factor; a factor of two on the reach
        keeps the cut far from where a factor could be active, so leaving the others out changes
        no message. It spares the Planning layer's traffic and rows with far neighbours. A robot
        has a few neighbours, for which Python's float arithmetic (the same IEEE operations as
        numpy's) costs less than numpy's calls."""
        x, y = position.tolist()
        reach_squared = self._reach_squared
        near = [n for n, (px, py) in zip(ids, points) if (px - x) * (px - x) + (py - y) * (py - y) <= reach_squared]
        return np.array(near, dtype=np.int64)

    def receive(self, robot_id: int, messages: list[LayerMessage], neighbours: np.ndarray, positions: np.ndarray) -> None:
        """Load the neighbours' plans; `neighbours` are the robots heard last round on any
        layer, at `positions`.

        Under message loss a robot is often not heard for a round or two; it stays known for
        `PlanningParams.hold_rounds` rounds (deleting it at once let robots collide):
        - it is still addressed (`recipients`), at its last known position, so that a plan of
          this robot still reaches it if its own messages are the ones lost;
        - its collision factors keep its last plan, moved on in time as it would have followed
          it (`HeldPlan.at`): a plan left where it was sent lags the robot by V_max per second.
        A neighbour within reach whose plan came addressed to others only has not heard this
        robot for a while: its rows are held likewise. Only a neighbour that left this robot out
        for being beyond reach loses its rows at once."""
        heard = neighbours.tolist()
        self.last_position.update(zip(heard, positions.tolist()))
        silent = {n: rounds + 1 for n, rounds in self.silent_rounds.items()}
        silent.update(dict.fromkeys(heard, 0))
        self.silent_rounds = {n: rounds for n, rounds in silent.items() if rounds <= self.params.hold_rounds}
        for n in self.last_position.keys() - self.silent_rounds.keys():
            del self.last_position[n]
        if not len(self.collision) and all(m.addressed_to(robot_id) is None for m in messages):
            # No rows and none to come (most rounds of a robot with nobody near): every held
            # plan is empty (a held neighbour gains no rows), so none need be kept.
            self.held_plans.clear()
            return
        held = {n for n, rounds in self.silent_rounds.items() if rounds}
        deaf = self._within_reach_but_unaddressed(robot_id, messages)
        if deaf:
            messages = [m for m in messages if m.sender not in deaf]
            held |= deaf
        for n in held - self.held_plans.keys():
            rows = self.collision.neighbour == n
            self.held_plans[n] = HeldPlan(
                self.advances, self.times[self.collision.variable[rows]], self.collision.remote_eta[rows].copy(),
                self.collision.remote_lam[rows].copy(), self.collision.remote_mean[rows].copy(),
            )
        for n in self.held_plans.keys() - held:
            del self.held_plans[n]
        keep = np.union1d(neighbours, sorted(held)) if held else neighbours
        receive_messages(self.collision, robot_id, messages, keep, forget_unaddressed=True)
        for n, plan in self.held_plans.items():
            rows = self.collision.neighbour == n
            eta, mean = plan.at((self.advances - plan.advances) * self.dt)
            self.collision.remote_eta[rows], self.collision.remote_mean[rows] = eta, mean

    def recipients(self, position: np.ndarray) -> np.ndarray:
        """Whom this robot's plan goes to: every robot heard within the last `hold_rounds`
        rounds whose last known position is within reach (sorted ids)."""
        known = sorted(self.last_position)
        return self.within_reach(position, known, [self.last_position[n] for n in known])

    def _within_reach_but_unaddressed(self, robot_id: int, messages: list[LayerMessage]) -> set[int]:
        unaddressed = [m for m in messages if m.addressed_to(robot_id) is None]
        if not unaddressed:
            return set()
        points = [m.position.tolist() for m in unaddressed]
        return set(self.within_reach(self.beliefs.mean[0, :2], [m.sender for m in unaddressed], points).tolist())

    def outgoing(self, neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(variables, means, carried, eta, lam): every future state, to every neighbour."""
        eta, lam = self.collision.outgoing(self.beliefs, neighbours, self.future)
        return to_every_recipient(self.future, self.beliefs.mean[self.future], eta, lam)

    @property
    def plan(self) -> np.ndarray:
        """Belief means of every state, current first."""
        return self.beliefs.mean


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


def iterate_together(layers: list[PlanningLayer]) -> None:
    """One GBP iteration of the Planning layers of several robots built with the same
    parameters (the robots of one process), batched across them: the dynamics and collision
    messages and the beliefs. Each layer keeps its own state and ends
    as an iteration of its own would leave it, to the last bit."""
    beliefs = [layer.beliefs for layer in layers]
    dynamics_counts = update_together([layer.dynamics for layer in layers], beliefs)
    collision_counts = update_inter_together([layer.collision for layer in layers], beliefs)
    for layer, dynamics_count, collision_count in zip(layers, dynamics_counts, collision_counts):
        layer.non_finite += dynamics_count + collision_count
    beliefs_together(layers)


def advance_together(layers: list[PlanningLayer], goals: np.ndarray) -> np.ndarray:
    """Move each layer (same parameters: the robots of one process) one dT along its plan and
    walk its horizon towards its goal (`goals` (n, 2)) at V_max, stopping on the goal once
    within one step of it; returns the new current states (n, 4). Row by row the arithmetic of
    a layer alone, so each gets the numbers an advance of its own would give.

    The horizon walks from where its prior was, not from its belief: the belief lags behind
    the plan and would make the horizon overshoot and oscillate about the goal. It never runs
    further ahead of the robot than V_max * T_H, so a blocked robot's plan stays reachable."""
    first = layers[0]
    plans = np.stack([layer.beliefs.mean[:2] for layer in layers])
    current = plans[:, 0] + (plans[:, 1] - plans[:, 0]) * first.dt / first.times[1]
    horizon = np.stack([layer.horizon[:2] for layer in layers])
    offset = goals - horizon
    distance = np.hypot(offset[:, 0], offset[:, 1])
    walking = distance > first.max_speed * first.dt
    velocity = np.zeros_like(offset)
    np.divide(offset, distance[:, None], out=velocity, where=walking[:, None])
    velocity *= first.max_speed
    target = np.empty((len(layers), DIM))
    target[:, :2] = np.where(walking[:, None], horizon + velocity * first.dt, goals)
    target[:, 2:] = velocity
    furthest = first.max_speed * first.times[-1]
    lead = target[:, :2] - current[:, :2]
    lead_distance = np.hypot(lead[:, 0], lead[:, 1])
    ahead = lead_distance > furthest
    target[ahead, :2] = current[ahead, :2] + lead[ahead] * (furthest / lead_distance[ahead])[:, None]
    set_end_priors(layers, current, target)
    for layer in layers:
        layer.advances += 1
    beliefs_together(layers)
    return current


def set_end_priors(layers: list[PlanningLayer], currents: np.ndarray, horizons: np.ndarray) -> None:
    """Each layer's priors at the ends of its plan, from its current and horizon states (n, 4):
    very strong on the current state; on the horizon, `sigma_horizon` on position and very
    strong on velocity."""
    p = layers[0].params
    current_eta, current_lam = information_from_moments(currents, p.sigma_fixed)
    sigma = np.array([p.sigma_horizon, p.sigma_horizon, p.sigma_fixed, p.sigma_fixed])
    horizon_eta, horizon_lam = information_from_moments(horizons, sigma)
    for index, layer in enumerate(layers):
        layer.prior_eta[0], layer.prior_lam[0] = current_eta[index], current_lam[index]
        layer.prior_eta[-1], layer.prior_lam[-1] = horizon_eta[index], horizon_lam[index]
        layer.horizon = horizons[index]


def beliefs_together(layers: list[PlanningLayer]) -> None:
    """Each layer's beliefs from its prior and its last messages, as `beliefs_of` would make
    them, for several layers at once: prior, then dynamics, then collision messages.

    The dynamics factors chain the states (factor j joins states j and j + 1, as `__init__`
    lays them), so a state gets at most the message of factor j - 1, then that of factor j:
    two array additions give what np.add.at gives, in its order, to the bit."""
    k = layers[0].times.size
    eta = np.stack([layer.prior_eta for layer in layers])
    lam = np.stack([layer.prior_lam for layer in layers])
    msg_eta = np.stack([layer.dynamics.msg_eta for layer in layers])
    msg_lam = np.stack([layer.dynamics.msg_lam for layer in layers])
    eta[:, 1:] += msg_eta[:, :, 1]
    lam[:, 1:] += msg_lam[:, :, 1]
    eta[:, :-1] += msg_eta[:, :, 0]
    lam[:, :-1] += msg_lam[:, :, 0]
    for layer, layer_eta, layer_lam in zip(layers, eta, lam):
        if len(layer.collision):
            layer.collision.add_to(layer_eta, layer_lam)
    mean = means(eta.reshape(-1, DIM), lam.reshape(-1, DIM, DIM)).reshape(len(layers), k, DIM)
    for layer, layer_eta, layer_lam, layer_mean in zip(layers, eta, lam, mean):
        layer.beliefs = Beliefs(layer_eta, layer_lam, layer_mean)
