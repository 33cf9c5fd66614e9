"""The wire format of layer messages: msgpack with a schema version, arrays as raw bytes.

A message that does not decode, has another version, inconsistent shapes or numbers that are
not finite raises `CodecError`; the receiving link counts it and drops it, so nothing that
arrives can crash a robot or poison a belief.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import math

import msgpack
import numpy as np

SCHEMA_VERSION = 2
MAX_PAYLOAD_BYTES = 16 * 1024 * 1024
_DTYPES = {"<f8": np.float64, "<i8": np.int64, "|u1": np.uint8}


class CodecError(ValueError):
    """A payload that is not a valid layer message."""


class LayerShape(NamedTuple):
    """The shape of a layer's messages: its number of variables, their dimension, and whether
    its precisions travel as their diagonals, (m, d) (Information, whose precisions are all
    diagonal), or whole, (m, d, d)."""

    variables: int
    dim: int
    diagonal: bool

    def precisions(self, rows: int) -> tuple[int, ...]:
        """The shape of the precisions of `rows` message rows."""
        return (rows, self.dim) if self.diagonal else (rows, self.dim, self.dim)


@dataclass(frozen=True)
class LayerMessage:
    """What one robot tells its neighbours about one layer in one round.

    `recipients` (r,) are sorted ids; `variables` (n,) the sorted indices of the shared
    variables (cells, planning states, the goal) that any of them gets; `mean` their belief
    means where the receiver relinearises at them, else an empty array. Each recipient gets its
    own subset of the variables (a robot shares different cells with each neighbour):
    `carried` (r, n) says which. `eta` (m, d) and `lam` (m, d, d), m = carried.sum(), are the
    variable-to-factor messages towards each recipient's halves of the shared factors, the
    first recipient's variables first. A layer whose precisions are all diagonal
    (Information) sends `lam` as its diagonals, (m, d), as its `LayerShape` says.
    """

    sender: int
    layer: str
    round: int
    position: np.ndarray
    recipients: np.ndarray
    variables: np.ndarray
    mean: np.ndarray
    carried: np.ndarray
    eta: np.ndarray
    lam: np.ndarray


def _pack_array(array: np.ndarray, dtype: str) -> dict:
    """`tobytes` lays out any array in C order, so only another dtype needs a copy first."""
    data = array if array.dtype == _DTYPES[dtype] else array.astype(_DTYPES[dtype])
    return {"t": dtype, "s": list(data.shape), "b": data.tobytes()}


def _unpack_array(obj, name: str, finite: bool = True) -> np.ndarray:
    """`finite`: refuse numbers that are not finite here (layer messages leave it to `check`)."""
    if not isinstance(obj, dict) or set(obj) != {"t", "s", "b"}:
        raise CodecError(f"{name}: not an array")
    dtype, shape, data = obj["t"], obj["s"], obj["b"]
    if not isinstance(dtype, str) or dtype not in _DTYPES:
        raise CodecError(f"{name}: dtype {dtype!r} not allowed")
    if not isinstance(data, bytes):
        raise CodecError(f"{name}: its data are not bytes")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise CodecError(f"{name}: bad shape {shape!r}")
    if math.prod(shape) * np.dtype(_DTYPES[dtype]).itemsize != len(data):
        raise CodecError(f"{name}: {len(data)} bytes do not fill shape {shape}")
    array = np.frombuffer(data, dtype=_DTYPES[dtype]).reshape(shape)
    if finite and array.dtype.kind == "f" and not np.isfinite(array).all():
        raise CodecError(f"{name}: numbers that are not finite")
    return array


ARRAY_FIELDS = {
    "p": "position", "to": "recipients", "x": "variables", "m": "mean", "c": "carried", "e": "eta", "L": "lam",
}
ARRAY_DTYPES = {
    "position": np.float64, "recipients": np.int64, "variables": np.int64, "mean": np.float64,
    "carried": np.uint8, "eta": np.float64, "lam": np.float64,
}


def encode(message: LayerMessage) -> bytes:
    body = {
        "v": SCHEMA_VERSION,
        "s": message.sender,
        "l": message.layer,
        "r": message.round,
        "p": _pack_array(message.position, "<f8"),
        "to": _pack_array(message.recipients, "<i8"),
        "x": _pack_array(message.variables, "<i8"),
        "m": _pack_array(message.mean, "<f8"),
        "c": _pack_array(message.carried, "|u1"),
        "e": _pack_array(message.eta, "<f8"),
        "L": _pack_array(message.lam, "<f8"),
    }
    return msgpack.packb(body, use_bin_type=True)


FIELDS = {"s", "l", "r", *ARRAY_FIELDS}


def encoded_size(message: LayerMessage) -> int:
    """`len(encode(message))` of a checked message without packing it: what a message nobody
    outside its process hears would have cost on the wire, counted all the same. In msgpack
    every map and list here has a one-byte header, and an integer, a string or a bytes field
    takes the smallest form that holds it."""
    shapes = (
        message.position.shape, message.recipients.shape, message.variables.shape, message.mean.shape, message.carried.shape,
        message.eta.shape, message.lam.shape,
    )
    return _FIXED_SIZE + _int_size(message.sender) + _str_size(message.layer) + _int_size(message.round) + _arrays_size(shapes)


@functools.lru_cache(maxsize=4096)
def _arrays_size(shapes: tuple[tuple[int, ...], ...]) -> int:
    """The size of the arrays of `shapes`, in the order of `ARRAY_DTYPES`, as `_pack_array`
    packs them: a robot's messages have a few shapes, so each is counted once."""
    size = 0
    for shape, (_, itemsize) in zip(shapes, _ITEM_SIZES):
        length = math.prod(shape) * itemsize
        size += length + (2 if length < 1 << 8 else 3 if length < 1 << 16 else 5) + sum(_int_size(n) for n in shape)
    return size


def _int_size(value: int) -> int:
    """A non-negative integer's msgpack size."""
    return 1 if value < 128 else 2 if value < 1 << 8 else 3 if value < 1 << 16 else 5 if value < 1 << 32 else 9


@functools.lru_cache(maxsize=64)
def _str_size(text: str) -> int:
    length = len(text.encode())
    return length + (1 if length < 32 else 2 if length < 1 << 8 else 3 if length < 1 << 16 else 5)


_ITEM_SIZES = [(name, np.dtype(dtype).itemsize) for name, dtype in ARRAY_DTYPES.items()]
# What every message has: the map's header, its keys, the schema version, and for each array
# its map's header, the keys "t", "s" and "b", its dtype (as `_pack_array` names it) and the
# shape list's header.
_FIXED_SIZE = (
    1 + sum(_str_size(key) for key in ("v", "s", "l", "r", *ARRAY_FIELDS)) + _int_size(SCHEMA_VERSION)
    + sum(1 + _str_size("t") + _str_size(np.dtype(dtype).str) + _str_size("s") + _str_size("b") + 1 for dtype in ARRAY_DTYPES.values())
)


def _unpack_map(payload: bytes) -> dict:
    """A msgpack map of our schema version, version key removed; CodecError otherwise."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise CodecError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as error:  # msgpack raises several unrelated types on garbage
        raise CodecError(f"not msgpack: {error}") from None
    if not isinstance(body, dict) or not _is_count(version := body.pop("v", None)) or version != SCHEMA_VERSION:
        raise CodecError("not a payload of schema version %d" % SCHEMA_VERSION)
    return body


def decode(payload: bytes, shapes: dict[str, LayerShape]) -> LayerMessage:
    """Decode and check a payload; `shapes` maps a layer to the shape of its messages."""
    body = _unpack_map(payload)
    if set(body) != FIELDS:
        raise CodecError("unexpected fields")
    arrays = {name: _unpack_array(body[key], name, finite=False) for key, name in ARRAY_FIELDS.items()}
    for name, dtype in ARRAY_DTYPES.items():
        if arrays[name].dtype != dtype:
            raise CodecError(f"{name}: {arrays[name].dtype} where {np.dtype(dtype)} belongs")
    carried = arrays["carried"]
    if carried.size and carried.max() > 1:
        raise CodecError("carried: bytes other than 0 and 1")
    arrays["carried"] = carried.view(bool)
    return check(LayerMessage(body["s"], body["l"], body["r"], **arrays), shapes)


def check(message: LayerMessage, shapes: dict[str, LayerShape]) -> LayerMessage:
    """The message if it is a valid layer message for `shapes`, else CodecError: what `decode`
    checks beyond the wire format, so a message that never went through bytes (one a robot of
    the same process published) passes the very same checks. The numbers are read in one
    compiled pass (`_number_faults`), the faults it finds reported in the order of the shapes'."""
    sender, layer, round_index = message.sender, message.layer, message.round
    if not (_is_count(sender) and _is_count(round_index)):
        raise CodecError("sender and round must be non-negative integers")
    if not isinstance(layer, str) or layer not in shapes:
        raise CodecError(f"unknown layer {layer!r}")
    shape = shapes[layer]
    n_variables, dim = shape.variables, shape.dim
    position, recipients, variables, mean = message.position, message.recipients, message.variables, message.mean
    carried, eta, lam = message.carried, message.eta, message.lam
    for name, array in (("position", position), ("mean", mean), ("eta", eta), ("lam", lam)):
        if array.dtype != np.float64:
            raise CodecError(f"{name}: {array.dtype} where float64 belongs")
    for name, array in (("variables", variables), ("recipients", recipients)):
        if array.dtype != np.int64:
            raise CodecError(f"{name}: {array.dtype} where int64 belongs")
    if position.shape != (2,) or variables.ndim != 1 or recipients.ndim != 1:
        raise CodecError("bad position, variables or recipients shape")
    n, r = variables.shape[0], recipients.shape[0]
    if carried.dtype != bool or carried.shape != (r, n) or mean.ndim != 2 or eta.ndim != 2 or lam.ndim not in (2, 3):
        # Arrays the kernel cannot read, which the shape checks below refuse, saying how many rows carried holds.
        faults, m = 0, int(carried.sum()) if carried.dtype == bool and carried.shape == (r, n) else 0
    else:
        row_size, step = (dim, 1) if shape.diagonal else (dim * dim, dim + 1)
        faults, m = _number_faults_kernel()(variables, n_variables, recipients, carried, position, mean, eta, lam, row_size, step)
    if faults & _VARIABLES_FAULT:
        raise CodecError("variables out of range or not strictly increasing")
    if faults & _RECIPIENTS_FAULT:
        raise CodecError("recipients not strictly increasing")
    if mean.shape not in ((0, dim), (n, dim)):
        raise CodecError(f"mean shape {mean.shape} does not fit {n} variables of dimension {dim}")
    if carried.dtype != bool or carried.shape != (r, n):
        raise CodecError(f"carried must be {r} x {n} booleans, not {carried.dtype} {carried.shape}")
    lam_shape = shape.precisions(m)
    if eta.shape != (m, dim) or lam.shape != lam_shape:
        raise CodecError(f"message shapes {eta.shape}, {lam.shape} do not fit {m} rows of dimension {dim} (precisions {lam_shape})")
    if faults & _NON_FINITE_FAULT:
        raise CodecError("position, mean, eta or lam: numbers that are not finite")
    if faults & _NEGATIVE_FAULT:
        raise CodecError("negative precision on a diagonal")
    return message


_VARIABLES_FAULT, _RECIPIENTS_FAULT, _NON_FINITE_FAULT, _NEGATIVE_FAULT = 1, 2, 4, 8


def compile_check() -> None:
    """Compile the check's kernel now (or load it from the cache), not at the first message."""
    _number_faults_kernel()


@functools.cache
def _number_faults_kernel():
    """`_number_faults` compiled by numba on first use (numba takes a second to import, which a
    command that checks no message should not pay), or loaded from its cache on disk; one
    signature per shape of precisions (diagonals, whole), read-only arrays of any layout
    (writable ones convert), so it compiles once and never mid-run."""
    from numba import njit, types

    def arrays(dtype, *dimensions: int) -> list:
        return [types.Array(dtype, ndim, "A", readonly=True) for ndim in dimensions]

    ids, count = arrays(types.int64, 1)[0], types.int64
    signatures = [
        types.UniTuple(types.int64, 2)(ids, count, ids, *arrays(types.boolean, 2), *arrays(types.float64, 1, 2, 2, lam_dimensions), count, count)
        for lam_dimensions in (2, 3)
    ]
    return njit(signatures, cache=True, nogil=True)(_number_faults)


def _number_faults(variables, n_variables, recipients, carried, position, mean, eta, lam, row_size, step) -> tuple[int, int]:  # pragma: no mutate block (numba compiles it: tests/mutation/hand_mutants.py)
    """(faults, carried count) of a message whose arrays have the right kinds: variables not
    strictly increasing within [0, n_variables), recipients not strictly increasing from 0, a
    float field with a number that is not finite, a negative precision on a diagonal: in each
    `row_size` numbers of `lam`, those `step` apart from the first (diagonals: all of them)."""
    faults = 0
    previous = -1
    for value in variables:
        if value <= previous:
            faults |= _VARIABLES_FAULT
        previous = value
    if previous >= n_variables:
        faults |= _VARIABLES_FAULT
    previous = -1
    for value in recipients:
        if value <= previous:
            faults |= _RECIPIENTS_FAULT
        previous = value
    carried_count = 0
    for value in carried.flat:
        if value:
            carried_count += 1
    for value in position.flat:
        if not math.isfinite(value):
            faults |= _NON_FINITE_FAULT
    for value in mean.flat:
        if not math.isfinite(value):
            faults |= _NON_FINITE_FAULT
    for value in eta.flat:
        if not math.isfinite(value):
            faults |= _NON_FINITE_FAULT
    index = 0
    for value in lam.flat:
        if not math.isfinite(value):
            faults |= _NON_FINITE_FAULT
        elif value < 0.0 and index % row_size % step == 0:
            faults |= _NEGATIVE_FAULT
        index += 1
    return faults, carried_count


def _is_count(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 0


def encode_record(record: dict) -> bytes:
    """Telemetry and control records: a flat map of names to ints, floats, strings, nested
    maps of those, or numpy arrays (bytes as uint8, other whole numbers as int64, the rest as
    float64), with the schema version. A record that would exceed the payload limit is a
    CodecError here, where it is made, not a silent drop where it arrives."""
    body = {"v": SCHEMA_VERSION}
    for name, value in record.items():
        body[name] = _pack_value(value)
    payload = msgpack.packb(body, use_bin_type=True)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise CodecError(f"a record of {len(payload)} bytes exceeds the payload limit, {MAX_PAYLOAD_BYTES}")
    return payload


def _pack_value(value):
    if isinstance(value, np.ndarray):
        if value.dtype == np.uint8:
            return _pack_array(value, "|u1")
        return _pack_array(value, "<i8" if value.dtype.kind in "iub" else "<f8")
    if isinstance(value, dict):
        return {"map": {str(k): _pack_value(v) for k, v in value.items()}}
    return value


def decode_record(payload: bytes) -> dict:
    """The inverse of encode_record; raises CodecError on anything else."""
    body = _unpack_map(payload)
    return {name: _unpack_value(value, name) for name, value in body.items()}


def _unpack_value(value, name):
    if isinstance(value, dict) and set(value) == {"map"} and isinstance(value["map"], dict):
        return {k: _unpack_value(v, f"{name}.{k}") for k, v in value["map"].items()}
    if isinstance(value, dict):
        return _unpack_array(value, name)
    return value
