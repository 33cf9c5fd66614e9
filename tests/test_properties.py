"""Property-based checks: nothing that arrives can raise out of the codec or make a GBP message
or belief non-finite."""

from __future__ import annotations

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarm.config import InformationParams
from swarm.gbp.kernels import compiled
from conftest import lone_information_layer
from swarm.layers.information import PSI, CellGrid
from swarm.messages import RoundMessages
from transport.codec import CodecError, decode, encode

from test_transport import SHAPES, message

GOOD = encode(message())
numbers = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_only_ever_raise_codec_error(payload):
    try:
        decode(payload, SHAPES)
    except CodecError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.integers(0, len(GOOD) - 1), st.integers(0, 255), st.integers(0, len(GOOD)))
def test_mutated_and_truncated_messages_decode_or_raise_codec_error(position, byte, cut):
    mutated = bytearray(GOOD)
    mutated[position] = byte
    for payload in (bytes(mutated), GOOD[:cut]):
        try:
            decoded = decode(payload, SHAPES)
        except CodecError:
            continue
        assert np.isfinite(decoded.eta).all() and np.isfinite(decoded.lam).all()


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(["v", "s", "l", "r", "p", "x", "m", "to", "e", "L", "zz"]),
                       st.one_of(st.integers(-2**63, 2**63 - 1), st.text(max_size=5), st.binary(max_size=8), st.none(), numbers,
                                 st.lists(st.integers(-9, 9), max_size=3), st.dictionaries(st.text(max_size=2), st.integers(-9, 9), max_size=3))))
def test_any_msgpack_map_only_ever_raises_codec_error(body):
    try:
        decode(msgpack.packb(body, use_bin_type=True), SHAPES)
    except CodecError:
        pass


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arrays(np.float64, (3, 8), elements=numbers), arrays(np.float64, (3, 8, 8), elements=numbers),
       arrays(np.float64, (3, 4), elements=numbers), arrays(np.float64, (3, 4, 4), elements=numbers))
def test_factor_messages_are_finite_after_the_guard(eta_f, lam_f, remote_eta, remote_lam):
    eta, lam, bad = np.empty((3, 4)), np.empty((3, 4, 4)), np.empty(3, dtype=bool)
    with np.errstate(all="ignore"):
        compiled().messages_to_owner(eta_f, lam_f, remote_eta, remote_lam, eta, lam, bad)
    assert np.isfinite(eta).all() and np.isfinite(lam).all()


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arrays(np.float64, (3, 4), elements=st.floats(-1e300, 1e300)),
       arrays(np.float64, (3, 4), elements=st.floats(0.0, 1e300)))
def test_extreme_but_valid_neighbour_messages_never_make_a_belief_non_finite(eta, diagonal):
    layers = lone_information_layer(CellGrid(30.0, 10.0), InformationParams(), comm_radius_m=50.0)
    incoming = message(sender=1, recipients=(0,), n=3)
    incoming = type(incoming)(1, "information", 0, incoming.position, np.array([0]), np.array([0, 4, 8]),
                              incoming.mean, incoming.carried, eta, diagonal)
    with np.errstate(all="ignore"):
        layers.receive([0], RoundMessages([0], [[incoming]]), [np.array([1])])
        layers.iterate(np.array([0]))
    assert all(np.isfinite(belief).all() for belief in layers.beliefs(np.arange(layers.grid.n_cells)))
    assert np.isfinite(layers.mean[0, :, PSI]).all()
