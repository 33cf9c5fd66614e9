"""Shared test helpers: small, fast scenarios built in code."""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing
import socket
import time

import numpy as np
import pytest

from swarm.gbp.factors import FactorKind
from swarm.layers.information import CellGrid, InformationLayer, InformationLayers

from sim.launch import spec_key
from sim.scenario import load_scenario, with_overrides
from transport.codec import decode_record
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


def lone_information_layer(grid: CellGrid, params, comm_radius_m: float) -> InformationLayer:
    """The Information layer of a robot alone in its process."""
    return InformationLayer(InformationLayers(grid, params, comm_radius_m, 1), 0)
