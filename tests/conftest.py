"""Shared test helpers: small, fast scenarios built in code."""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing
import socket
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pytest

from swarm.gbp.factors import FactorKind
from swarm.gbp.kernels import means, solve_rows
from swarm.layers.information import CellGrid, InformationLayers

from sim.run.launch import spec_key
from sim.scenario import load_scenario, with_overrides
from transport.codec import LayerMessage, decode_record
from transport.zenoh import TransportError, ZenohTransport, open_client


@pytest.fixture
def tiny_scenario():
    """Four robots in a 60 m world for a few seconds: every mechanism, in well under a second."""

    def make(**overrides):
        values = {
            "world.size_m": 60.0,
            "robots.count": 4,
            "robots.formation": "random",
            "radio.comm_radius_m": 30.0,
            "run.duration_s": 3.0,
            "scenario.seed": 3,
        }
        values.update(overrides)
        return with_overrides(load_scenario("scenarios/demo.toml"), values)

    return make


@pytest.fixture(autouse=True)
def no_process_left_behind():
    """Every process a test starts is stopped by the test itself."""
    yield
    deadline = time.monotonic() + 5.0
    while multiprocessing.active_children() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert multiprocessing.active_children() == []


def free_endpoint() -> str:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{probe.getsockname()[1]}"


@contextlib.asynccontextmanager
async def announced_run(endpoint: str, stop, tls=None):
    """An outsider's (transport, run name) at the hub `endpoint`, once it listens and announces
    a run; (None, None) if `stop` is set first."""
    session = None
    while session is None:
        try:
            session = open_client(endpoint, tls)
        except TransportError:
            if stop.is_set():
                yield None, None
                return
            await asyncio.sleep(0.02)
    with ZenohTransport(session) as transport:
        runs = []
        transport.subscribe(spec_key("*"), lambda key, payload: runs.append(decode_record(payload)["run"]))
        while not runs and not stop.is_set():
            await asyncio.sleep(0.01)
        yield (transport, runs[0]) if runs else (None, None)


class MessagePart(NamedTuple):
    """One recipient's share of a layer message: its variables, their means (None for a layer
    that sends none), and its rows of eta and lam."""

    variables: np.ndarray
    mean: np.ndarray | None
    eta: np.ndarray
    lam: np.ndarray


def message_part(message: LayerMessage, recipient: int) -> MessagePart | None:
    """What `message` tells `recipient` (None if not addressed), read as its docstring lays it
    out: recipient after recipient, each its carried variables' rows in order."""
    at = np.flatnonzero(message.recipients == recipient)
    if not len(at):
        return None
    index = int(at[0])
    carried = message.carried[index]
    low = int(np.count_nonzero(message.carried[:index]))
    high = low + int(np.count_nonzero(carried))
    mean = message.mean[carried] if message.mean.shape[0] else None
    return MessagePart(message.variables[carried], mean, message.eta[low:high], message.lam[low:high])


@dataclass
class Beliefs:
    """Beliefs of n variables of dimension d in information form, whole precisions (n, d, d),
    with their means by a solve: what the reference graphs of the GBP tests iterate on."""

    eta: np.ndarray
    lam: np.ndarray
    mean: np.ndarray

    @classmethod
    def of(cls, eta: np.ndarray, lam: np.ndarray) -> "Beliefs":
        return cls(eta, lam, means(eta, lam))


class LinearFactor(FactorKind):
    """h(x) = J x per row, with given J (n, m, arity*dim), z (n, m) and precision (n, m, m)."""

    def __init__(self, jacobian, measurement, precision, arity, dim):
        self.J = np.asarray(jacobian, dtype=float)
        self.z = np.asarray(measurement, dtype=float)
        self.L = np.asarray(precision, dtype=float)
        self.arity = arity
        self.dim = dim
        self.size = self.J.shape[1]
        assert self.J.shape[2] == arity * dim

    def measure(self, x):
        return np.einsum("nmd,nd->nm", self.J, x)

    def jacobian(self, x):
        return self.J

    def measurement(self, n):
        return self.z

    def precision(self, n):
        return self.L


def factor_to_variable(
    eta_f: np.ndarray,
    lam_f: np.ndarray,
    eta_in: np.ndarray,
    lam_in: np.ndarray,
    targets: tuple[int, ...] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The tests' reference for factor-to-variable messages, batched in numpy: from each factor
    to its variables, by Schur complement (the engine's are compiled: `chain_messages`,
    `messages_to_owner`, `consensus_update`).

    eta_f (n, D), lam_f (n, D, D): the factor potentials; eta_in (n, k, d), lam_in (n, k, d, d):
    the incoming variable-to-factor messages. For each target slot a, the potential plus the
    incoming messages of the other slots is marginalised onto a. Returns (n, len(targets), d) and
    (n, len(targets), d, d). Rows whose potential is zero (an inactive factor) give zero messages
    without a solve; a row whose solve fails comes out not finite, which `zero_non_finite_rows`
    zeroes.
    """
    n, k, d = eta_in.shape
    slots = tuple(range(k)) if targets is None else targets
    out_eta = np.zeros((n, len(slots), d))
    out_lam = np.zeros((n, len(slots), d, d))
    if n == 0:
        return out_eta, out_lam
    if k == 1:
        out_eta[:, 0] = eta_f
        out_lam[:, 0] = lam_f
        return out_eta, out_lam
    active = np.any(lam_f.reshape(n, -1) != 0.0, axis=1)
    if not active.all():
        sub_eta, sub_lam = factor_to_variable(
            eta_f[active], lam_f[active], eta_in[active], lam_in[active], slots
        )
        out_eta[active] = sub_eta
        out_lam[active] = sub_lam
        return out_eta, out_lam
    # Joint of the factor with every slot's incoming message; each target's own is removed below.
    joint_lam = lam_f.copy()
    joint_eta = eta_f.copy()
    for slot in range(k):
        block = slice(slot * d, (slot + 1) * d)
        joint_lam[:, block, block] += lam_in[:, slot]
        joint_eta[:, block] += eta_in[:, slot]
    for column, a in enumerate(slots):
        own = slice(a * d, (a + 1) * d)
        rest = np.r_[0 : a * d, (a + 1) * d : k * d]
        lam_ab = joint_lam[:, own][:, :, rest]
        rhs = np.concatenate([np.swapaxes(lam_ab, 1, 2), joint_eta[:, rest, None]], axis=2)
        solved = solve_rows(joint_lam[:, rest][:, :, rest], rhs)
        out_lam[:, column] = lam_f[:, own, own] - lam_ab @ solved[:, :, :d]
        out_eta[:, column] = eta_f[:, own] - (lam_ab @ solved[:, :, d:])[:, :, 0]
    return out_eta, out_lam


def zero_non_finite_rows(eta: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Replace every message that is not finite by a zero message, in place; return which it
    zeroed (eta's shape without its last axis). A message's precision is whatever `lam` holds
    per row of eta (its whole matrix or its diagonal): every number of it is looked at."""
    bad = ~np.isfinite(eta).all(axis=-1)
    bad |= ~np.isfinite(lam).reshape(*bad.shape, -1).all(axis=-1)
    if bad.any():
        eta[bad] = 0.0
        lam[bad] = 0.0
    return bad


def lone_information_layer(grid: CellGrid, params, comm_radius_m: float) -> InformationLayers:
    """The Information layers of a process with one robot (index 0)."""
    return InformationLayers(grid, params, comm_radius_m, 1)
