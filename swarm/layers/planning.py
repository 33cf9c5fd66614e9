"""Planning layer P (gbpplanner): a smooth, collision-free path towards the goal.

States [x, y, vx, vy] at increasingly spaced times over the horizon. The current state has a
very strong prior at where the robot is; the horizon state a prior that walks towards the goal
at V_max. Dynamics factors chain consecutive states; collision factors tie same-index future
states of connected robots.
"""

from __future__ import annotations

import numpy as np

from transport.codec import LayerMessage

from ..config import PlanningParams
from ..gbp.factors import DistanceFactor, DynamicsFactor
from ..gbp.graph import Beliefs, FactorStack, InterRobotStack, beliefs_of, scatter_messages, update_together
from ..gbp.kernels import information_from_moments, means
from .shared import receive_messages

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
        state = np.tile(np.concatenate([start, [0.0, 0.0]]), (k, 1))
        self.prior_eta, self.prior_lam = information_from_moments(state, FREE_STATE_SIGMA)
        self._set_current(state[0])
        self._set_horizon(state[-1])
        self.non_finite = 0
        self.silent_rounds: dict[int, int] = {}
        self.beliefs = self._beliefs()

    def _beliefs(self) -> Beliefs:
        return beliefs_of(self.prior_eta, self.prior_lam, [self.dynamics, self.collision])

    def _set_current(self, state: np.ndarray) -> None:
        eta, lam = information_from_moments(state[None, :], self.params.sigma_fixed)
        self.prior_eta[0], self.prior_lam[0] = eta[0], lam[0]

    def _set_horizon(self, state: np.ndarray) -> None:
        self.horizon = state
        p = self.params
        sigma = np.array([p.sigma_horizon, p.sigma_horizon, p.sigma_fixed, p.sigma_fixed])
        eta, lam = information_from_moments(state[None, :], sigma)
        self.prior_eta[-1], self.prior_lam[-1] = eta[0], lam[0]

    def within_reach(self, position: np.ndarray, neighbours: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """The neighbours (positions (n, 2)) whose plans could come within r_s of this robot's.

        Every planned state stays within about V_max * T_H of its robot, so robots further apart
        than twice that plus r_s share no active collision factor; a factor of two on the reach
        keeps the cut far from where a factor could be active, so leaving the others out changes
        no message. It spares the Planning layer's traffic and rows with far neighbours."""
        reach = 2.0 * (2.0 * self.max_speed * self.times[-1]) + self.collision.kind.threshold
        delta = positions - position
        return neighbours[np.einsum("ni,ni->n", delta, delta) <= reach**2]

    def receive(self, robot_id: int, messages: list[LayerMessage], neighbours: np.ndarray) -> None:
        """Load the neighbours' plans. A neighbour silent this round (every message of it lost
        or late) keeps its collision factors with its last plan for up to
        `PlanningParams.hold_rounds` rounds: a lost message is not a robot gone, and deleting
        its factors at once let robots collide under message loss."""
        heard = set(neighbours.tolist())
        known = heard | set(np.unique(self.collision.neighbour).tolist())
        self.silent_rounds = {n: 0 if n in heard else self.silent_rounds.get(n, 0) + 1 for n in known}
        held = [n for n, rounds in self.silent_rounds.items() if 0 < rounds <= self.params.hold_rounds]
        keep = np.union1d(neighbours, held) if held else neighbours
        receive_messages(self.collision, robot_id, messages, keep, forget_unaddressed=True)

    def iterate(self) -> None:
        iterate_together([self])

    def outgoing(self, neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        eta, lam = self.collision.outgoing(self.beliefs, neighbours, self.future)
        return self.future, self.beliefs.mean[self.future], eta, lam

    def advance(self, goal: np.ndarray) -> np.ndarray:
        """Move one dT along the plan and walk the horizon towards the goal at V_max (it stops
        on the goal once within one step of it); returns the new current state [x, y, vx, vy].

        The horizon walks from where its prior was, not from its belief: the belief lags behind
        the plan and would make the horizon overshoot and oscillate about the goal. It never runs
        further ahead of the robot than V_max * T_H, so a blocked robot's plan stays reachable."""
        mean = self.beliefs.mean
        current = mean[0] + (mean[1] - mean[0]) * self.dt / self.times[1]
        horizon = self.horizon
        offset = goal - horizon[:2]
        distance = float(np.hypot(*offset))
        step = self.max_speed * self.dt
        if distance > step:
            velocity = offset / distance * self.max_speed
            target = np.concatenate([horizon[:2] + velocity * self.dt, velocity])
        else:
            target = np.concatenate([goal, [0.0, 0.0]])
        reach = self.max_speed * self.times[-1]
        lead = target[:2] - current[:2]
        lead_distance = float(np.hypot(*lead))
        if lead_distance > reach:
            target[:2] = current[:2] + lead * (reach / lead_distance)
        self._set_current(current)
        self._set_horizon(target)
        self.beliefs = self._beliefs()
        return current

    @property
    def plan(self) -> np.ndarray:
        """Belief means of every state, current first."""
        return self.beliefs.mean


def iterate_together(layers: list[PlanningLayer]) -> None:
    """One GBP iteration of the Planning layers of several robots built with the same
    parameters (the robots of one process), batched across them where their factors have the
    same shape: the dynamics messages and the beliefs. Each layer keeps its own state and ends
    as an iteration of its own would leave it, to the last bit."""
    counts = update_together([layer.dynamics for layer in layers], [layer.beliefs for layer in layers])
    for layer, count in zip(layers, counts):
        layer.non_finite += count + layer.collision.update(layer.beliefs)
    k = layers[0].times.size
    offsets = k * np.arange(len(layers))
    eta = np.concatenate([layer.prior_eta for layer in layers])
    lam = np.concatenate([layer.prior_lam for layer in layers])
    # Prior, then dynamics, then collision messages, variable by variable, as `beliefs_of` adds them.
    variables = (layers[0].dynamics.variables[None] + offsets[:, None, None]).reshape(-1, 2)
    msg_eta = np.concatenate([layer.dynamics.msg_eta for layer in layers])
    msg_lam = np.concatenate([layer.dynamics.msg_lam for layer in layers])
    scatter_messages(eta, lam, variables, msg_eta, msg_lam)
    for layer, offset in zip(layers, offsets):
        if len(layer.collision):
            layer.collision.add_to(eta[offset : offset + k], lam[offset : offset + k])
    mean = means(eta, lam)
    for layer, offset in zip(layers, offsets):
        rows = slice(offset, offset + k)
        layer.beliefs = Beliefs(eta[rows], lam[rows], mean[rows])
